"""SimLingo's closed-loop controller: predicted waypoints -> steer, throttle, brake.

Coordinate convention (the frame the driving model predicts in): ego frame, metres, origin at the
ego vehicle, x forward, y right. A point with positive y lies to the right of the car, and steering
towards it is positive steer (CARLA's convention: steer +1 is full right).

- `path`: N >= 1 points along the road ahead (the model emits 20, 1 m apart). The lateral PID steers
  at one point on it, further ahead the faster the car goes.
- `speed_waypoints`: M >= 3 positions the car should reach every 0.25 s (the model emits 10, out to
  2.5 s). The longitudinal PID tracks the speed they imply.

Where the constants come from (all visible in `ControllerConfig`):
- SimLingo's agent (`team_code/agent_simlingo.py`, `control_pid` and `run_step`) and its
  `team_code/config_simlingo.py`: brake rules, clip_delta, clip_throttle, speed PID gains, stuck
  recovery.
- carla_garage's `team_code/nav_planner.py` `LateralPIDController`, which SimLingo uses unchanged:
  steer PID gains, window and the speed-dependent aim point (tuned there by Bayesian optimisation,
  hence the many digits).
- TransFuser's `transfuser_utils.PIDController`: the windowed PID itself.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from rtvla_edge.core.errors import InputError
from rtvla_edge.runtime.checks import finite_number, finite_points

# A waypoint farther than this from the car is not a plan but a fault (the driving runner's own
# bound, runtime.driving.MAX_WAYPOINT_DISTANCE_M); refusing it also bounds the arithmetic.
MAX_POINT_DISTANCE_M = 1000.0


@dataclass(frozen=True)
class Control:
    """One vehicle command, in CARLA's ranges."""

    steer: float  # [-1, 1], positive = right
    throttle: float  # [0, 1]
    brake: float  # 0.0 or 1.0: SimLingo brakes fully or not at all


@dataclass(frozen=True)
class ControllerConfig:
    # Longitudinal (config_simlingo.py)
    brake_speed: float = 0.4  # m/s: a desired speed below this brakes
    brake_ratio: float = 1.1  # current / desired speed above this brakes
    clip_delta: float = 1.0  # m/s: the largest speed error the throttle PID sees (TransFuser: 0.25)
    clip_throttle: float = 1.0  # TransFuser: 0.75
    speed_kp: float = 1.75
    speed_ki: float = 1.0
    speed_kd: float = 2.0
    speed_window: int = 20  # frames

    # Lateral (nav_planner.LateralPIDController defaults)
    path_spacing: float = 0.1  # m between resampled path points
    aim_speed_scale: float = 0.9755321901954155  # samples ahead per km/h
    aim_speed_offset: float = 1.9152884533402488  # samples
    aim_min_samples: int = 24  # 2.5 m ahead at 0.1 m spacing
    aim_max_samples: int = 105  # 10.6 m ahead
    steer_kp: float = 3.118357247806046
    steer_ki: float = 0.6406067986034124
    steer_kd: float = 1.3782508892109167
    steer_window: int = 6  # frames

    # Stuck recovery (config_simlingo.py; frames at CARLA's 20 Hz)
    stopped_speed: float = 0.1  # m/s: slower than this counts as stopped
    stuck_frames: int = 800  # 40 s stopped -> creep
    creep_frames: int = 15
    creep_throttle: float = 0.4


class PIDController:
    """TransFuser's windowed PID: the integral is the mean of the last `window` errors and the
    derivative the difference of the last two.

    `start_empty=False` starts with a window full of zeros, as TransFuser's PIDController (SimLingo's
    speed PID) does, so the integral ramps up over `window` frames; `start_empty=True` starts with no
    history, as LateralPIDController does. The gains were tuned with each behaviour, so both stay.
    """

    def __init__(self, kp: float, ki: float, kd: float, window: int, *, start_empty: bool = False):
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise InputError(f"PID window: expected an int >= 1, found {window!r}")
        self.kp, self.ki, self.kd = kp, ki, kd
        self._errors: deque[float] = deque([] if start_empty else [0.0] * window, maxlen=window)

    def step(self, error: float) -> float:
        self._errors.append(error)
        integral = sum(self._errors) / len(self._errors)
        derivative = self._errors[-1] - self._errors[-2] if len(self._errors) > 1 else 0.0
        return self.kp * error + self.ki * integral + self.kd * derivative


def resample_path(path: np.ndarray, spacing: float, max_samples: int | None = None) -> np.ndarray:
    """Points every `spacing` metres along the polyline ego origin -> path[0] -> ... -> path[-1],
    at most `max_samples` of them (the controller never aims past its farthest aim point, so a
    long path costs no more than a short one).

    Sample i lies (i + 1) * spacing metres along the path from the car, as in SimLingo. SimLingo
    interpolates with PCHIP (scipy); linear interpolation keeps the runtime free of scipy and, on
    points 1 m apart, differs by at most the sagitta of a 1 m chord (1.25 cm on a 10 m radius).
    """
    points = np.concatenate([np.zeros((1, 2)), path])  # (N + 1, 2)
    segments = np.linalg.norm(np.diff(points, axis=0), axis=1)  # (N,)
    # Repeated points would make the arc length non-increasing, which np.interp does not allow.
    moving = segments > 0
    points = np.concatenate([points[:1], points[1:][moving]])
    arc = np.concatenate([[0.0], np.cumsum(segments[moving])])
    end = arc[-1] if max_samples is None else min(arc[-1], (max_samples + 0.5) * spacing)
    stations = np.arange(spacing, end, spacing)
    if stations.size == 0:
        # A path shorter than one spacing (e.g. all points at the origin): SimLingo aims at its end.
        return points[-1:]
    return np.stack([np.interp(stations, arc, points[:, 0]), np.interp(stations, arc, points[:, 1])], axis=1)


def near_points(name: str, value: object, *, min_rows: int) -> np.ndarray:
    """finite_points, each within MAX_POINT_DISTANCE_M of the car."""
    points = finite_points(name, value, min_rows=min_rows)
    distance = np.hypot(points[:, 0], points[:, 1])
    far = int(distance.argmax())
    if distance[far] > MAX_POINT_DISTANCE_M:
        raise InputError(f"{name}: expected points within {MAX_POINT_DISTANCE_M:g} m of the ego vehicle, found "
                         f"{points[far].tolist()} at row {far}, {distance[far]:.4g} m away")
    return points


class WaypointController:
    """Turns one frame's predicted path and speed waypoints into a `Control`, SimLingo's way.

    Keeps state between frames (both PIDs' error windows, the stuck counter), so use one instance
    per vehicle and call `step` once per simulator tick (20 Hz in CARLA).
    """

    def __init__(self, config: ControllerConfig = ControllerConfig()):
        self.config = config
        self._speed_pid = PIDController(config.speed_kp, config.speed_ki, config.speed_kd, config.speed_window)
        self._steer_pid = PIDController(
            config.steer_kp, config.steer_ki, config.steer_kd, config.steer_window, start_empty=True
        )
        self._stopped_frames = 0
        self._creep_frames_left = 0

    def step(self, path: np.ndarray, speed_waypoints: np.ndarray, speed_mps: float) -> Control:
        # Check everything before touching any state: a rejected frame must not advance the PIDs.
        path = near_points("path", path, min_rows=1)
        speed_waypoints = near_points("speed_waypoints", speed_waypoints, min_rows=3)
        speed = finite_number("speed_mps", speed_mps)

        throttle, brake = self._longitudinal(speed_waypoints, speed)
        steer = self._lateral(path, speed)
        throttle, brake = self._recover_if_stuck(speed, throttle, brake)
        return Control(steer=steer, throttle=throttle, brake=1.0 if brake else 0.0)

    def _longitudinal(self, speed_waypoints: np.ndarray, speed: float) -> tuple[float, bool]:
        c = self.config
        # Speed waypoints are positions at t = 0.25, 0.5, 0.75 s ...: waypoints 0 and 2 are 0.5 s
        # apart, so twice the distance between them is the mean speed over that span, in m/s.
        # (SimLingo indexes them as half_second - 2 and one_second - 2 at 20 fps / 5 = 4 per second.)
        desired = float(np.linalg.norm(speed_waypoints[2] - speed_waypoints[0])) * 2.0
        brake = desired < c.brake_speed or speed / desired > c.brake_ratio
        delta = float(np.clip(desired - speed, 0.0, c.clip_delta))
        # The PID steps on every frame, braking or not, as in SimLingo: its window stays in time.
        throttle = float(np.clip(self._speed_pid.step(delta), 0.0, c.clip_throttle))
        return (0.0 if brake else throttle), brake

    def _lateral(self, path: np.ndarray, speed: float) -> float:
        c = self.config
        dense = resample_path(path, c.path_spacing, max_samples=c.aim_max_samples + 1)
        speed_kmh = speed * 3.6
        aim = int(np.clip(c.aim_speed_scale * speed_kmh + c.aim_speed_offset, c.aim_min_samples, c.aim_max_samples))
        aim_x, aim_y = dense[min(aim, len(dense) - 1)]
        heading = math.atan2(aim_y, aim_x)  # radians, positive = aim point to the right
        # The gains were tuned on the angle in units of 90 degrees (a leftover scaling, per
        # LateralPIDController's own comment), so the PID sees it that way.
        steer = float(np.clip(self._steer_pid.step(math.degrees(heading) / 90.0), -1.0, 1.0))
        return round(steer, 3)  # SimLingo rounds steer to 3 decimals before sending it

    def _recover_if_stuck(self, speed: float, throttle: float, brake: bool) -> tuple[float, bool]:
        c = self.config
        self._stopped_frames = self._stopped_frames + 1 if speed < c.stopped_speed else 0
        # As in SimLingo, the counter is not reset when the creep starts: the creep re-arms on every
        # frame the car is still stopped, so it pushes until the car moves and `creep_frames` frames
        # counted from the last stopped one.
        if self._stopped_frames > c.stuck_frames:
            self._creep_frames_left = c.creep_frames
        if self._creep_frames_left > 0:
            self._creep_frames_left -= 1
            return max(c.creep_throttle, throttle), False
        return throttle, brake
