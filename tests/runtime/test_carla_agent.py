"""The CARLA leaderboard adapter: GNSS and compass conventions, route planning, the agent loop.

Conventions checked here (CARLA's): world x east, y SOUTH; compass 0 = facing north (world -y),
increasing clockwise (pi/2 = east); ego frame x forward, y right.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from rtvla_edge.core.errors import InputError
from rtvla_edge.core.scenes import synthetic_frame
from rtvla_edge.runtime import carla_agent
from rtvla_edge.runtime.carla_agent import (
    BRAKE_FRAMES, EARTH_RADIUS_EQUA, RoutePlanner, RTVLAAgent, VehicleControl, as_recorded, gnss_to_world,
    load_agent_options, world_to_ego,
)
from rtvla_edge.runtime.log_reader import load_log


def location_to_gps(x: float, y: float, lat_ref: float = 0.0, lon_ref: float = 0.0) -> tuple[float, float]:
    """The leaderboard's `_location_to_gps` (route_manipulation.py), transcribed: world -> (lat, lon)."""
    scale = math.cos(lat_ref * math.pi / 180.0)
    mx = scale * lon_ref * math.pi * EARTH_RADIUS_EQUA / 180.0
    my = scale * EARTH_RADIUS_EQUA * math.log(math.tan((90.0 + lat_ref) * math.pi / 360.0))
    mx += x
    my -= y
    lon = mx * 180.0 / (math.pi * EARTH_RADIUS_EQUA * scale)
    lat = 360.0 * math.atan(math.exp(my / (EARTH_RADIUS_EQUA * scale))) / math.pi - 90.0
    return lat, lon


# --- GNSS and compass ------------------------------------------------------------------------------
@pytest.mark.parametrize("lat_ref, lon_ref", [(0.0, 0.0), (42.0, 2.0), (-33.9, 151.2)])
@pytest.mark.parametrize("x, y", [(0.0, 0.0), (120.5, -37.25), (-4000.0, 2500.0)])
def test_gnss_to_world_inverts_the_leaderboards_location_to_gps(x, y, lat_ref, lon_ref):
    lat, lon = location_to_gps(x, y, lat_ref, lon_ref)
    assert gnss_to_world(lat, lon, lat_ref, lon_ref) == pytest.approx([x, y], abs=1e-6)


def test_north_is_minus_y_and_east_is_plus_x():
    metres_per_degree = EARTH_RADIUS_EQUA * math.pi / 180.0  # 111,319.49 m on the equator
    north = gnss_to_world(1e-4, 0.0)
    east = gnss_to_world(0.0, 1e-4)
    assert north == pytest.approx([0.0, -1e-4 * metres_per_degree], rel=1e-6)
    assert east == pytest.approx([1e-4 * metres_per_degree, 0.0], rel=1e-9)


@pytest.mark.parametrize("compass, world_point, expected", [
    (0.0, (0.0, -10.0), (10.0, 0.0)),  # facing north: a point north is straight ahead
    (0.0, (10.0, 0.0), (0.0, 10.0)),  # facing north: east is to the right
    (0.0, (-10.0, 0.0), (0.0, -10.0)),  # ... and west to the left
    (math.pi / 2, (10.0, 0.0), (10.0, 0.0)),  # facing east: east is ahead
    (math.pi / 2, (0.0, 10.0), (0.0, 10.0)),  # facing east: south is to the right
    (math.pi, (0.0, -10.0), (-10.0, 0.0)),  # facing south: north is behind
    (-math.pi / 2, (0.0, -10.0), (0.0, 10.0)),  # facing west: north is to the right
])
def test_world_to_ego_follows_the_compass(compass, world_point, expected):
    ego = world_to_ego(np.array([world_point]), np.zeros(2), compass)
    assert ego[0] == pytest.approx(expected, abs=1e-9)


def test_a_gnss_target_north_of_the_car_is_straight_ahead():
    car = gnss_to_world(*location_to_gps(100.0, 50.0))
    target = gnss_to_world(*location_to_gps(100.0, 30.0))  # 20 m north (smaller y)
    assert world_to_ego(target[None], car, 0.0)[0] == pytest.approx([20.0, 0.0], abs=1e-6)


# --- route planner ---------------------------------------------------------------------------------
def north_route(count: int = 20, spacing: float = 5.0) -> np.ndarray:
    return np.stack([np.zeros(count), -spacing * np.arange(count)], axis=1)


def test_route_planner_targets_the_next_two_points_and_drops_reached_ones():
    planner = RoutePlanner(north_route())  # y = 0, -5, -10, ...
    # 10 m short of the route start nothing is within 7.5 m: the targets are route points 1 and 2.
    assert planner.step(np.array([0.0, 10.0])).tolist() == [[0.0, -5.0], [0.0, -10.0]]
    assert len(planner) == 20
    # At y = -12 the farthest point within 7.5 m is -5 (7 m away, not -10 at 2 m): it counts as
    # reached and the one before it is dropped, so the targets are the two after it.
    assert planner.step(np.array([0.0, -12.0])).tolist() == [[0.0, -10.0], [0.0, -15.0]]
    assert len(planner) == 19


def test_route_planner_keeps_the_last_two_points():
    planner = RoutePlanner(north_route(count=4))
    targets = planner.step(np.array([0.0, -15.0]))
    assert len(planner) == 2
    assert targets.tolist() == [[0.0, -15.0], [0.0, -15.0]]
    single = RoutePlanner(np.array([[3.0, 4.0]]))
    assert single.step(np.zeros(2)).tolist() == [[3.0, 4.0], [3.0, 4.0]]


def test_route_planner_rejects_a_bad_route():
    with pytest.raises(InputError, match="route"):
        RoutePlanner(np.zeros((0, 2)))


# --- options ---------------------------------------------------------------------------------------
def test_options_from_a_bundle_directory_or_a_file(tmp_path, tiny_bundle):
    assert load_agent_options(tiny_bundle).bundle == tiny_bundle
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps({"bundle": "b", "providers": ["cpu"], "record_frames": 5, "lat_ref": 1}))
    options = load_agent_options(conf)
    assert (options.bundle, options.providers, options.record_frames) == (tmp_path / "b", ("cpu",), 5)
    assert options.lat_ref == 1 and options.lon_ref == 0.0
    toml = tmp_path / "agent.toml"
    toml.write_text(f'bundle = "{tiny_bundle}"\ndeadline_ms = 80.0\n')
    assert load_agent_options(toml).deadline_ms == 80.0


@pytest.mark.parametrize("content, match", [
    ({"bundle": "b", "speed_limit": 3}, "unknown option"),
    ({"providers": ["cpu"]}, "missing 'bundle'"),
    ({"bundle": "b", "record_frames": True}, "record_frames"),
    ([1, 2], "expected an object"),
])
def test_bad_options_name_the_problem(tmp_path, content, match):
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps(content))
    with pytest.raises(InputError, match=match):
        load_agent_options(conf)


# --- the agent loop --------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def camera_frame(seed: int) -> np.ndarray:
    """CARLA's camera format: (512, 1024, 4) uint8 BGRA."""
    bgr = synthetic_frame(seed)
    frame = np.concatenate([bgr, np.full(bgr.shape[:2] + (1,), 255, np.uint8)], axis=2)
    frame.flags.writeable = False  # shared between tests
    return frame


def sensor_data(frame_index: int, position=(0.0, 0.0), compass: float = 0.0, speed: float = 4.0) -> dict:
    lat, lon = location_to_gps(*position)
    return {
        "rgb_front": (frame_index, camera_frame(frame_index % 3)),
        "speed": (frame_index, {"speed": speed}),
        "gps": (frame_index, np.array([lat, lon, 0.0])),
        "imu": (frame_index, np.array([0.0, 0.0, 9.81, 0.0, 0.0, 0.0, compass])),
    }


@pytest.fixture
def agent(tiny_bundle, tmp_path):
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps({"bundle": str(tiny_bundle), "record_frames": 8, "deadline_ms": 1000.0}))
    agent = RTVLAAgent()
    agent.setup(str(conf))
    route = [location_to_gps(*point) for point in north_route(count=30)]
    agent.set_global_plan([({"lat": lat, "lon": lon, "z": 0.0}, 4) for lat, lon in route], [(None, 4)] * len(route))
    return agent


def test_sensors_are_simlingos_rig(agent):
    sensors = {s["id"]: s for s in agent.sensors()}
    assert set(sensors) == {"rgb_front", "speed", "gps", "imu"}
    assert sensors["rgb_front"] == {"type": "sensor.camera.rgb", "x": -1.5, "y": 0.0, "z": 2.0, "roll": 0.0,
                                    "pitch": 0.0, "yaw": 0.0, "width": 1024, "height": 512, "fov": 110.0,
                                    "id": "rgb_front"}
    assert sensors["speed"]["type"] == "sensor.speedometer"
    assert sensors["gps"]["type"] == "sensor.other.gnss"
    assert sensors["imu"]["type"] == "sensor.other.imu"


def test_brakes_for_the_first_frames_then_drives_with_valid_controls(agent):
    controls = [agent.run_step(sensor_data(i), timestamp=i / 20.0) for i in range(BRAKE_FRAMES + 3)]
    assert all(isinstance(c, VehicleControl) for c in controls)  # no `carla` package here
    for c in controls[:BRAKE_FRAMES]:
        assert (c.steer, c.throttle, c.brake) == (0.0, 0.0, 1.0)
    for c in controls[BRAKE_FRAMES:]:
        assert -1.0 <= c.steer <= 1.0 and 0.0 <= c.throttle <= 1.0 and c.brake in (0.0, 1.0)
        assert c.hand_brake is False and c.reverse is False


def test_the_log_holds_exactly_what_the_model_saw(agent, tmp_path):
    frames = [sensor_data(i, position=(0.0, -2.0 * i)) for i in range(3)]
    for i, data in enumerate(frames):
        agent.run_step(data, timestamp=i / 20.0)
    log = load_log(agent.dump_recording(tmp_path / "log"))
    assert [e.frame_id for e in log.entries] == [0, 1, 2]
    for entry, data in zip(log.entries, frames):
        assert np.array_equal(entry.image, as_recorded(data["rgb_front"][1]))
        assert entry.speed == 4.0
        assert entry.plan["path"].shape == (20, 2) and entry.plan["brake"] == 1.0
    # Facing north at the start of a north-going route (points every 5 m), the point 5 m ahead
    # counts as reached: the targets are the next two, straight ahead.
    np.testing.assert_allclose(log.entries[0].target_points, [[10.0, 0.0], [15.0, 0.0]], atol=1e-6)


def test_a_nan_compass_keeps_the_last_heading(agent, tmp_path):
    agent.run_step(sensor_data(0, compass=math.pi / 2), timestamp=0.0)
    agent.run_step(sensor_data(1, compass=float("nan")), timestamp=0.05)
    first, second = load_log(agent.dump_recording(tmp_path / "log")).entries
    assert second.plan["compass"] == first.plan["compass"] == pytest.approx(math.pi / 2)
    assert np.array_equal(second.target_points, first.target_points)


def assert_braked_for(agent, control, reason: str) -> None:
    """The tick sent a full brake and recorded why: the route goes on."""
    assert (control.steer, control.throttle, control.brake) == (0.0, 0.0, 1.0)
    assert re.search(reason, agent.faults[-1].reason), agent.faults[-1].reason
    assert agent.faults[-1].frame_id == agent.frame_id


@pytest.mark.parametrize("sensor_id", ["rgb_front", "speed", "gps", "imu"])
def test_a_missing_sensor_brakes_and_names_it(agent, sensor_id):
    data = sensor_data(0)
    del data[sensor_id]
    assert_braked_for(agent, agent.run_step(data, timestamp=0.0), f"InputError: .*'{sensor_id}' is missing")


@pytest.mark.parametrize("sensor_id, value, match", [
    ("speed", (0, {"velocity": 3.0}), "speed"),
    ("speed", (0, {"speed": -1.5}), r"expected a speed in \[-1, 100\] m/s \(negative: rolling back\), found -1.5"),
    ("speed", (0, {"speed": 250.0}), r"found 250.0"),
    ("gps", (0, [0.0, 0.0]), r"\[lat, lon, alt\]"),
    ("imu", (0, [0.0] * 6), "compass"),
    ("rgb_front", (0, np.zeros((4, 4), np.float32)), "BGRA"),
    ("rgb_front", (0, np.zeros((0, 1024, 4), np.uint8)), r"expected a 1024x512 image, found an empty frame"),
    ("rgb_front", (0, np.zeros((256, 512, 4), np.uint8)),
     r"expected the declared sensor's 1024x512 \(W x H\), found 512x256; frames are not resized"),
    ("gps", np.zeros(3), "frame, data"),
])
def test_malformed_readings_brake_with_the_reason(agent, sensor_id, value, match):
    data = sensor_data(0)
    data[sensor_id] = value
    assert_braked_for(agent, agent.run_step(data, timestamp=0.0), match)
    assert agent.tick_stats().faults == 1
    agent.run_step(sensor_data(1), timestamp=0.05)  # the next tick runs as usual
    assert agent.tick_stats().faults == 1 and len(agent.recorder) == 1


@pytest.mark.parametrize("speed", [-0.05, -1.0, -1e-9])
def test_a_rolling_back_speedometer_is_a_normal_reading(agent, tmp_path, speed):
    """The leaderboard's speedometer is signed: rolling back gives -0.05 m/s, which crashed the route."""
    for i in range(BRAKE_FRAMES + 1):
        agent.run_step(sensor_data(i, speed=speed), timestamp=i / 20.0)
    assert list(agent.faults) == []
    assert load_log(agent.dump_recording(tmp_path / "log")).entries[-1].speed == 0.0


def test_the_deadline_covers_the_whole_tick(agent, monkeypatch):
    """A slow step outside the graph (here the controller) is a missed tick, not only a slow graph."""
    agent.options = dataclasses.replace(agent.options, deadline_ms=30.0)
    slow_step = agent.controller.step

    def slow(*args):
        time.sleep(0.04)
        return slow_step(*args)

    monkeypatch.setattr(agent.controller, "step", slow)
    agent.run_step(sensor_data(0), timestamp=0.0)
    stats = agent.tick_stats()
    assert stats.deadline_misses == 1 and stats.last_tick_ms > 40.0
    assert agent.runner.stats().deadline_misses == 0  # the graph alone was in time (deadline 1 s)


def test_an_unsound_plan_brakes(agent, monkeypatch):
    step = agent.runner.step
    monkeypatch.setattr(agent.runner, "step", lambda *a: dataclasses.replace(step(*a), output_error="path: NaN"))
    for i in range(BRAKE_FRAMES + 1):
        control = agent.run_step(sensor_data(i), timestamp=i / 20.0)
    assert_braked_for(agent, control, r"InputError: driving outputs: path: NaN")


def test_an_unexpected_error_anywhere_in_the_tick_brakes_and_is_logged(agent, monkeypatch, caplog):
    def fail(*args, **kwargs):
        raise RuntimeError("onnxruntime: CUDA failure 700")

    monkeypatch.setattr(agent.runner, "step", fail)
    with caplog.at_level("WARNING", logger="rtvla_edge.runtime.carla_agent"):
        control = agent.run_step(sensor_data(0), timestamp=0.0)
    assert_braked_for(agent, control, r"^RuntimeError: onnxruntime: CUDA failure 700$")
    assert "frame 0: braking: RuntimeError: onnxruntime: CUDA failure 700" in caplog.text


def test_run_step_without_a_route_brakes_and_says_so(tiny_bundle):
    agent = RTVLAAgent()
    agent.setup(tiny_bundle)
    assert_braked_for(agent, agent.run_step(sensor_data(0), timestamp=0.0), "set_global_plan")


def test_entry_point_names_the_agent_class():
    assert getattr(carla_agent, carla_agent.get_entry_point()) is RTVLAAgent


def test_imports_without_torch_onnx_carla_or_the_leaderboard():
    blocked = "; ".join(f"sys.modules[{m!r}] = None" for m in ("torch", "onnx", "carla", "leaderboard"))
    code = f"import sys; {blocked}; import rtvla_edge.runtime.carla_agent, rtvla_edge.runtime.overlay"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_under_the_leaderboard_it_is_an_autonomous_agent_returning_carla_controls(tmp_path):
    """Stand-ins for the leaderboard's base class and carla's VehicleControl, in a fresh interpreter."""
    agents = tmp_path / "leaderboard" / "autoagents"
    agents.mkdir(parents=True)
    (tmp_path / "leaderboard" / "__init__.py").write_text("")
    (agents / "__init__.py").write_text("")
    (agents / "autonomous_agent.py").write_text(textwrap.dedent("""
        class AutonomousAgent:
            def __init__(self, carla_host, carla_port, debug=False):
                self._global_plan = None
            def set_global_plan(self, global_plan_gps, global_plan_world_coord):
                self._global_plan = global_plan_gps[::2]  # the real one downsamples the route
    """))
    (tmp_path / "carla.py").write_text("class VehicleControl:\n    def __init__(self, **kw): self.kw = kw\n")
    code = textwrap.dedent("""
        from leaderboard.autoagents.autonomous_agent import AutonomousAgent
        from rtvla_edge.runtime import carla_agent
        agent = carla_agent.RTVLAAgent("localhost", 2000, False)
        assert isinstance(agent, AutonomousAgent)
        agent.set_global_plan(list(range(10)), list(range(10)))
        assert agent._global_plan == [0, 2, 4, 6, 8], agent._global_plan
        assert carla_agent._vehicle_control_type().__module__ == "carla"
    """)
    path = os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")]))
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "PYTHONPATH": path})
