"""A CARLA leaderboard agent that drives with an RT-VLA bundle, SimLingo's way.

    leaderboard ──set_global_plan(gps route)──> RoutePlanner (world metres)
               ──run_step(input_data, t)──> GNSS -> world position, compass -> heading
                                            two route points -> ego-frame target points
                                            JPEG round trip -> DrivingRunner.step -> plan
                                            WaypointController -> VehicleControl
                                            Recorder.record (bounded; dump_recording on demand)

Give the leaderboard this file (`--agent .../rtvla_edge/runtime/carla_agent.py --agent-config CONF`),
or, to keep this package's folder off its sys.path (it imports agent files by path), a file of your
own holding `from rtvla_edge.runtime.carla_agent import RTVLAAgent, get_entry_point`. Under the
leaderboard the class is one of its `AutonomousAgent`s; without it (tests, replay) a plain class
with the same methods. CONF is a bundle directory, or a JSON/TOML file naming the
bundle and options (`AgentOptions`). The language branch never runs here: the recorder keeps the
last seconds so that a failure can be explained offline (`rtvla-edge explain`), off the control loop.

Coordinate frames and conventions (CARLA's; checked in tests/runtime/test_carla_agent.py):
- CARLA world: metres, x east, y SOUTH, z up (Unreal is left-handed). Yaw is measured from +x
  towards +y, i.e. clockwise seen from above.
- GNSS: CARLA computes (lat, lon) from the world location with a Mercator projection about the
  map's geo-reference (lat_ref, lon_ref); `gnss_to_world` is the exact inverse of the
  leaderboard's `_location_to_gps`. CARLA's towns use (0, 0), which is the default here.
- IMU compass: radians, 0 = facing north (world -y), increasing clockwise (pi/2 = east, +x).
  CARLA yaw = compass - pi/2 (TransFuser's `preprocess_compass`).
- Ego frame (the model's, the controller's, the log's): origin at the ego vehicle, x forward,
  y right, metres. A point north of a car with compass 0 is straight ahead (+x); a point east of
  it is to its right (+y).

Frames the model sees: SimLingo's agent JPEG-encodes and decodes every camera frame to match its
JPEG training data. Here the round trip uses exactly the recorder's encoding (alpha dropped, cv2
JPEG at `JPEG_QUALITY`, decoded as BGR), so the image stored in the log decodes to the very pixels
the model drove on, and offline explanation re-computes the same visual tokens bit for bit. (The
cost: one extra JPEG encode per frame, as the recorder encodes the frame again.)

Where this differs from SimLingo's agent (team_code/agent_simlingo.py):
- No unscented Kalman filter on the GNSS fix: the leaderboard's GNSS noise (~0.5 m) reaches the
  target points unfiltered.
- The first BRAKE_FRAMES controls sent are full brake. SimLingo sends its computed control and
  feeds "brake" only to its filter's motion model, relying on CARLA not moving the car yet.
- The speed goes to the model as measured; SimLingo rounds it to 0.1 m/s for its text prompt.

The vehicle loop never crashes a route (`run_step`):
- The leaderboard's speedometer is signed (the forward component of the velocity): a car rolling
  back on a slope reads slightly negative. Down to -ROLLBACK_MPS (carla_sensors) it is taken as 0 m/s; below that,
  or above the runner's MAX_SPEED_MPS, or not a finite number, the reading is invalid.
- A camera frame must be a non-empty uint8 image of exactly the size `sensors()` declared; another
  size is a fault, never resized.
- A tick whose inputs are invalid, whose plan is not finite or not plausible
  (`Plan.output_error`), or that raises anywhere (route planner, runner, controller, recorder)
  sends a full-brake control; its reason is kept in `faults` (the last MAX_FAULTS), counted in
  `tick_stats()` and logged as a warning, and the next tick runs as usual.
- The deadline covers the whole tick, from `run_step`'s entry to the control it returns (JPEG round
  trip, route planner, runner, controller, recorder), not the graph alone.
"""

from __future__ import annotations

import logging
import math
import numbers
import os
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rtvla_edge.core.config import CameraConfig
from rtvla_edge.core.errors import AgentConfigError, InputError
from rtvla_edge.core.schema import Bool, Int, List, Number, Object, String, check
from rtvla_edge.core.untrusted import read_json, read_toml
from rtvla_edge.runtime.carla_sensors import (
    CAMERA_ID, GNSS_ID, IMU_ID, SPEED_ID, check_camera_frame, compass_reading, gnss_reading, reading, speed_reading,
)
from rtvla_edge.runtime.controller import Control, WaypointController
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.recorder import Recorder

try:  # the leaderboard instantiates and drives `AutonomousAgent`s; elsewhere there is no base to have
    from leaderboard.autoagents.autonomous_agent import AutonomousAgent as _AgentBase
except ModuleNotFoundError:
    _AgentBase = object

EARTH_RADIUS_EQUA = 6378137.0  # m, the constant of CARLA's and the leaderboard's GNSS simulation
CARLA_FPS = 20.0
BRAKE_FRAMES = 40  # SimLingo holds the brake while CARLA settles the spawned car
JPEG_QUALITY = 95  # cv2's default, what SimLingo's agent round trip uses
ROUTE_MIN_DISTANCE = 7.5  # m: a route point this close is reached (SimLingo's route_planner_min_distance)
ROUTE_MAX_DISTANCE = 50.0  # m of route, from the oldest point, searched for reached points

MAX_FAULTS = 1000  # faults kept in `faults` (all are counted)
SAFE_STOP = Control(steer=0.0, throttle=0.0, brake=1.0)

log = logging.getLogger(__name__)



def get_entry_point() -> str:
    """The leaderboard asks the agent module for its class name."""
    return "RTVLAAgent"


# --- geometry -------------------------------------------------------------------------------------
def gnss_to_world(lat: float, lon: float, lat_ref: float = 0.0, lon_ref: float = 0.0) -> np.ndarray:
    """(lat, lon) in degrees -> CARLA world (x east, y south) in metres.

    The leaderboard's `_location_to_gps` (and CARLA's `GeoLocation::Transform`) maps world (x, y)
    to Mercator coordinates about the reference, mx = mx_ref + x and my = my_ref - y, with

        scale = cos(lat_ref)
        mx = scale * R * radians(lon)      my = scale * R * ln(tan((90 + lat) * pi / 360))

    and this solves those two lines for x and y.
    """
    scale = math.cos(math.radians(lat_ref))
    mx = scale * EARTH_RADIUS_EQUA * math.radians(lon)
    my = scale * EARTH_RADIUS_EQUA * math.log(math.tan((90.0 + lat) * math.pi / 360.0))
    mx_ref = scale * EARTH_RADIUS_EQUA * math.radians(lon_ref)
    my_ref = scale * EARTH_RADIUS_EQUA * math.log(math.tan((90.0 + lat_ref) * math.pi / 360.0))
    return np.array([mx - mx_ref, my_ref - my])


def world_to_ego(points: np.ndarray, position: np.ndarray, compass: float) -> np.ndarray:
    """World points (N, 2) -> the ego frame (x forward, y right) of a car at `position` heading `compass`.

    With yaw = compass - pi/2 the car's forward axis in the world is (cos yaw, sin yaw) and its right
    axis (-sin yaw, cos yaw) (y points south, so "right" is a clockwise quarter turn): the ego
    coordinates are the projections of the offset on those two axes.
    """
    yaw = compass - math.pi / 2.0
    offset = np.asarray(points, dtype=np.float64) - position  # (N, 2)
    forward = offset[:, 0] * math.cos(yaw) + offset[:, 1] * math.sin(yaw)
    right = -offset[:, 0] * math.sin(yaw) + offset[:, 1] * math.cos(yaw)
    return np.stack([forward, right], axis=1)


class RoutePlanner:
    """TransFuser's and SimLingo's route planner: drops the route points the car has reached.

    On every step, among the points within `max_distance` of route (counted from the oldest kept
    point), the farthest one closer to the car than `min_distance` counts as reached and every point
    before it is dropped; the last two points are never dropped. The next two points are the
    target points.
    """

    def __init__(self, route: np.ndarray, min_distance: float = ROUTE_MIN_DISTANCE,
                 max_distance: float = ROUTE_MAX_DISTANCE):
        route = np.asarray(route, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] != 2 or len(route) < 1 or not np.isfinite(route).all():
            raise InputError(f"route: expected (N >= 1, 2) finite world points, found shape {route.shape}")
        self.min_distance, self.max_distance = min_distance, max_distance
        self._points = deque(route)
        # Length of the segment ending at each point (0 for the first), computed once.
        self._segments = deque(np.concatenate([[0.0], np.linalg.norm(np.diff(route, axis=0), axis=1)]))

    def __len__(self) -> int:
        return len(self._points)

    def step(self, position: np.ndarray) -> np.ndarray:
        """The next two target points (2, 2), world metres, after dropping the reached ones."""
        to_drop, farthest_in_range, along_route = 0, -math.inf, 0.0
        for i in range(1, len(self._points)):
            if along_route > self.max_distance:
                break
            along_route += self._segments[i]
            distance = float(np.linalg.norm(self._points[i] - position))
            if farthest_in_range < distance <= self.min_distance:
                farthest_in_range, to_drop = distance, i
        for _ in range(min(to_drop, len(self._points) - 2)):
            self._points.popleft()
            self._segments.popleft()
        first = self._points[1] if len(self._points) > 1 else self._points[0]
        second = self._points[2] if len(self._points) > 2 else first
        return np.stack([first, second])


# --- configuration --------------------------------------------------------------------------------
@dataclass(frozen=True)
class AgentOptions:
    bundle: Path
    providers: tuple[str, ...] = ("cpu",)
    allow_downgrade: bool = False
    threads: int | None = None
    deadline_ms: float = 1e3 / CARLA_FPS  # one simulator tick
    record_frames: int = 10 * int(CARLA_FPS)  # the last 10 s
    lat_ref: float = 0.0  # the map's geo-reference; CARLA's towns use (0, 0)
    lon_ref: float = 0.0


# A config file names a handful of options (~200 bytes); one of more than 64 KiB is no config.
MAX_CONFIG_BYTES = 64 << 10
_OPTIONS = {"bundle": String(), "providers": List(String(), min_length=1), "allow_downgrade": Bool(),
            "threads": Int(1), "deadline_ms": Number(0.0, open_low=True), "record_frames": Int(1),
            "lat_ref": Number(-90.0, 90.0), "lon_ref": Number(-180.0, 180.0)}


def load_agent_options(path_to_conf_file: str | os.PathLike) -> AgentOptions:
    """A bundle directory (all defaults), or a .json / .toml file of `AgentOptions` fields.

    In a file, `bundle` is required and a relative path is taken from the file's directory.
    """
    path = Path(path_to_conf_file)
    if path.is_dir():
        return AgentOptions(bundle=path)
    if not path.is_file():
        raise InputError(f"agent config {path}: expected a bundle directory or a .json/.toml file, found nothing")
    label = f"agent config {path}"
    if path.suffix.lower() == ".json":
        raw = read_json(path, MAX_CONFIG_BYTES, label=label, kind="an agent config", error=AgentConfigError)
    elif path.suffix.lower() == ".toml":
        raw = read_toml(path, MAX_CONFIG_BYTES, label=label, kind="an agent config", error=AgentConfigError)
    else:
        raise InputError(f"agent config {path}: expected a bundle directory or a .json/.toml file")
    if not isinstance(raw, dict):
        raise AgentConfigError(f"agent config {path}: expected an object of options, found {type(raw).__name__}")
    unknown = sorted(set(raw) - set(_OPTIONS))
    if unknown:
        raise AgentConfigError(f"agent config {path}: unknown option(s) {unknown}; expected some of {sorted(_OPTIONS)}")
    if "bundle" not in raw:
        raise AgentConfigError(f"agent config {path}: missing 'bundle' (the bundle directory)")
    check(raw, Object({"bundle": _OPTIONS["bundle"]}, _OPTIONS), label=label, error=AgentConfigError)
    options = {**raw, "bundle": path.parent / raw["bundle"]}
    if "providers" in options:
        options["providers"] = tuple(options["providers"])
    return AgentOptions(**options)


# --- the agent ------------------------------------------------------------------------------------
@dataclass
class VehicleControl:
    """carla.VehicleControl's fields, for runs without the `carla` package (mutable, as carla's is)."""

    throttle: float = 0.0
    steer: float = 0.0
    brake: float = 0.0
    hand_brake: bool = False
    reverse: bool = False
    manual_gear_shift: bool = False
    gear: int = 0


def _vehicle_control_type():
    try:
        import carla  # only a simulator host has it
    except ModuleNotFoundError:
        return VehicleControl
    return carla.VehicleControl


@dataclass(frozen=True)
class TickFault:
    """A tick that sent SAFE_STOP instead of the model's control, and why."""

    frame_id: int
    timestamp: float
    reason: str  # "<ErrorType>: message"


@dataclass(frozen=True)
class TickStats:
    ticks: int  # run_step calls
    faults: int  # ticks that braked because of a fault
    deadline_ms: float
    deadline_misses: int  # ticks whose whole run_step took longer than deadline_ms
    last_tick_ms: float


def as_recorded(frame: np.ndarray) -> np.ndarray:
    """The BGR image the recorder's log will decode `frame` to (module docstring: frames the model sees)."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] not in (3, 4) \
            or frame.size == 0:
        found = f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__
        raise InputError(f"input_data[{CAMERA_ID!r}]: expected a non-empty uint8 (H, W, 4) BGRA or (H, W, 3) "
                         f"BGR image, found {found}")
    bgr = cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR) if frame.shape[2] == 4 else frame
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(bgr), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise InputError(f"input_data[{CAMERA_ID!r}]: JPEG encoding failed for shape {frame.shape}")
    return cv2.imdecode(jpeg, cv2.IMREAD_COLOR)


class RTVLAAgent(_AgentBase):
    """The leaderboard's agent interface: `setup`, `sensors`, `set_global_plan`, `run_step`, `destroy`.

    No `__init__` of its own: the leaderboard constructs agents with its own arguments and then
    calls `setup`; `set_global_plan` may come before or after `setup`, so the route planner is made
    on the first step.
    """

    _global_plan = None
    _global_plan_world_coord = None

    def setup(self, path_to_conf_file) -> None:
        self.options = load_agent_options(path_to_conf_file)
        self.runner = DrivingRunner(self.options.bundle, providers=self.options.providers,
                                    allow_downgrade=self.options.allow_downgrade, threads=self.options.threads,
                                    deadline_ms=self.options.deadline_ms)
        self.camera = CameraConfig(**self.runner.bundle.manifest["camera"])
        self.controller = WaypointController()
        self.recorder = Recorder(max_frames=self.options.record_frames, fps=CARLA_FPS, jpeg_quality=JPEG_QUALITY)
        self.frame_id = -1  # counts run_step calls from 0: the id the log records
        self.faults: deque[TickFault] = deque(maxlen=MAX_FAULTS)
        self._fault_count = self._deadline_misses = 0
        self._last_tick_ms = 0.0
        self._route: RoutePlanner | None = None
        self._compass = 0.0
        self._control_type = _vehicle_control_type()

    def tick_stats(self) -> TickStats:
        return TickStats(ticks=self.frame_id + 1, faults=self._fault_count, deadline_ms=self.options.deadline_ms,
                         deadline_misses=self._deadline_misses, last_tick_ms=self._last_tick_ms)

    def sensors(self) -> list[dict]:
        """SimLingo's sensor rig: the front camera the bundle was trained with, IMU, GNSS, speedometer."""
        c = self.camera
        return [
            {"type": "sensor.camera.rgb", "x": c.x, "y": c.y, "z": c.z, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
             "width": c.width, "height": c.height, "fov": c.fov_deg, "id": CAMERA_ID},
            {"type": "sensor.other.imu", "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
             "sensor_tick": 1.0 / CARLA_FPS, "id": IMU_ID},
            {"type": "sensor.other.gnss", "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
             "sensor_tick": 0.01, "id": GNSS_ID},
            {"type": "sensor.speedometer", "reading_frequency": CARLA_FPS, "id": SPEED_ID},
        ]

    def set_global_plan(self, global_plan_gps, global_plan_world_coord) -> None:
        """The route: [({'lat', 'lon', 'z'}, RoadOption)] and [(carla.Transform, RoadOption)].

        Under the leaderboard its base class stores them (downsampled, as for every agent).
        """
        if hasattr(super(), "set_global_plan"):
            super().set_global_plan(global_plan_gps, global_plan_world_coord)
        else:
            self._global_plan, self._global_plan_world_coord = list(global_plan_gps), list(global_plan_world_coord)
        self._route = None

    def run_step(self, input_data: dict, timestamp: float):
        """One simulator tick -> a VehicleControl. Never raises: a faulty tick brakes (module docstring)."""
        start = time.perf_counter()
        self.frame_id += 1
        try:
            control = self._drive(input_data, timestamp, start)
        except Exception as exc:  # the vehicle loop: a crash would end the route, a brake is safe
            control = SAFE_STOP
            self._fault(timestamp, f"{type(exc).__name__}: {exc}")
        tick_ms = (time.perf_counter() - start) * 1e3
        self._last_tick_ms = tick_ms
        self._deadline_misses += tick_ms > self.options.deadline_ms
        return self._control_type(steer=control.steer, throttle=control.throttle, brake=control.brake)

    def _drive(self, input_data: dict, timestamp: float, start: float) -> Control:
        camera = self.camera
        frame = check_camera_frame(reading(input_data, CAMERA_ID), camera.height, camera.width)
        speed = speed_reading(reading(input_data, SPEED_ID))
        position = gnss_to_world(*gnss_reading(reading(input_data, GNSS_ID)), self.options.lat_ref, self.options.lon_ref)
        compass = compass_reading(reading(input_data, IMU_ID))
        if compass is not None:  # CARLA's IMU now and then reports NaN: keep the last heading
            self._compass = compass
        target_points = world_to_ego(self._route_planner().step(position), position, self._compass)

        plan = self.runner.step(as_recorded(frame), speed, target_points)
        if not plan.ok:
            raise InputError(f"driving outputs: {plan.output_error}")
        control = self.controller.step(plan.path, plan.speed_waypoints, speed)
        if self.frame_id < BRAKE_FRAMES:
            control = SAFE_STOP
        self.recorder.record(frame, frame_id=self.frame_id, timestamp=timestamp, speed=speed,
                             target_points=target_points,
                             plan={"path": plan.path, "speed_waypoints": plan.speed_waypoints,
                                   "latency_ms": plan.latency_ms, "inference_ms": plan.inference_ms,
                                   "deadline_missed": plan.deadline_missed, "steer": control.steer,
                                   "throttle": control.throttle, "brake": control.brake,
                                   "world_position": position, "compass": self._compass,
                                   "tick_ms": (time.perf_counter() - start) * 1e3})  # up to this record
        return control

    def _fault(self, timestamp: object, reason: str) -> None:
        stamp = float(timestamp) if isinstance(timestamp, numbers.Real) else math.nan
        self.faults.append(TickFault(self.frame_id, stamp, reason))
        self._fault_count += 1
        log.warning("frame %d: braking: %s", self.frame_id, reason)

    def dump_recording(self, directory: str | os.PathLike) -> Path:
        """Write the last `record_frames` frames as a log for `rtvla-edge explain` (atomic)."""
        return self.recorder.dump(directory)

    def destroy(self, results=None) -> None:
        """Called by the leaderboard after each route (some versions pass its results): release the
        sessions before the next setup."""
        self.runner = None

    def _route_planner(self) -> RoutePlanner:
        if self._route is None:
            if not self._global_plan:
                raise InputError("run_step: no route; set_global_plan(global_plan_gps, ...) must come first")
            route = [gnss_to_world(*_plan_point(i, entry), self.options.lat_ref, self.options.lon_ref)
                     for i, entry in enumerate(self._global_plan)]
            self._route = RoutePlanner(np.array(route))
        return self._route


def _plan_point(index: int, entry: object) -> tuple[float, float]:
    point = entry[0] if isinstance(entry, (tuple, list)) and len(entry) == 2 else None
    lat, lon = (point.get("lat"), point.get("lon")) if isinstance(point, dict) else (None, None)
    if not all(isinstance(v, numbers.Real) and math.isfinite(v) for v in (lat, lon)):
        raise InputError(f"global_plan_gps[{index}]: expected ({{'lat': deg, 'lon': deg, 'z': m}}, RoadOption), "
                         f"found {entry!r}")
    return float(lat), float(lon)
