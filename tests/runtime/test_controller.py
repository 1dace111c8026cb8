"""SimLingo's waypoint controller on hand-made waypoints (ego frame: x forward, y right, metres)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from rtvla_edge.core.errors import InputError
from rtvla_edge.runtime.controller import ControllerConfig, PIDController, WaypointController, resample_path


def straight_path() -> np.ndarray:
    return np.stack([np.arange(1.0, 21.0), np.zeros(20)], axis=1)  # (20, 2), 1 m apart


def curve(sign: float) -> np.ndarray:
    """A 20 m arc of radius 15 m bending right (sign +1) or left (sign -1)."""
    angles = np.arange(1, 21) / 15.0
    return np.stack([15.0 * np.sin(angles), sign * 15.0 * (1 - np.cos(angles))], axis=1)


def speed_waypoints(speed_mps: float) -> np.ndarray:
    """Straight ahead at a constant speed: positions every 0.25 s for 2.5 s."""
    t = np.arange(1, 11) * 0.25
    return np.stack([speed_mps * t, np.zeros(10)], axis=1)  # (10, 2)


STOP = np.zeros((10, 2))  # every speed waypoint at the same point: the model wants to stand still


def test_straight_below_desired_speed_drives_straight_ahead():
    control = WaypointController().step(straight_path(), speed_waypoints(5.0), 2.0)
    assert control.steer == 0.0
    assert control.throttle > 0.0
    assert control.brake == 0.0


def test_curves_steer_towards_their_side_symmetrically():
    left = WaypointController().step(curve(-1.0), speed_waypoints(5.0), 5.0)
    right = WaypointController().step(curve(+1.0), speed_waypoints(5.0), 5.0)
    assert left.steer < -0.05
    assert right.steer > 0.05
    assert left.steer == pytest.approx(-right.steer)


def test_stop_waypoints_brake_fully():
    control = WaypointController().step(straight_path(), STOP, 3.0)
    assert control.brake == 1.0
    assert control.throttle == 0.0


def test_desired_speed_is_twice_the_distance_between_waypoints_0_and_2():
    # Waypoints 0 and 2 are 1.0 m apart (over 0.5 s), so the desired speed is 2.0 m/s, whatever
    # the later waypoints say; brake above 2.0 * 1.1 = 2.2 m/s.
    wps = speed_waypoints(2.0)
    wps[3:] = [[50.0, 0.0]] * 7
    assert WaypointController().step(straight_path(), wps, 2.15).brake == 0.0
    assert WaypointController().step(straight_path(), wps, 2.25).brake == 1.0


def test_overspeed_brakes_and_cuts_throttle():
    control = WaypointController().step(straight_path(), speed_waypoints(5.0), 6.0)  # 6 / 5 > 1.1
    assert control.brake == 1.0
    assert control.throttle == 0.0


def test_a_fast_car_aims_further_down_the_path():
    # Straight for 6 m, then bending right: at standstill the aim point (2.5 m) is on the straight
    # part, at 72 km/h (about 7.3 m ahead) it is already in the bend.
    path = straight_path()
    path[6:, 1] = 0.3 * (path[6:, 0] - 6.0) ** 2
    assert WaypointController().step(path, speed_waypoints(5.0), 0.0).steer == 0.0
    assert WaypointController().step(path, speed_waypoints(25.0), 20.0).steer > 0.0


def test_limits_hold_over_random_waypoint_sequences():
    rng = np.random.default_rng(0)
    controller = WaypointController()
    for _ in range(500):
        path = np.cumsum(rng.normal([1.0, 0.0], [1.0, 2.0], size=(20, 2)), axis=0)
        speed_wps = np.cumsum(rng.normal(0.0, rng.uniform(0.0, 10.0), size=(10, 2)), axis=0)
        control = controller.step(path, speed_wps, float(rng.uniform(-1.0, 40.0)))
        assert -1.0 <= control.steer <= 1.0
        assert 0.0 <= control.throttle <= 1.0
        assert control.brake in (0.0, 1.0)
        assert control.brake == 0.0 or control.throttle == 0.0


def test_pid_is_the_windowed_transfuser_pid():
    # Zero-filled window of 3: integral = mean([0, 0, 1]), derivative = 1 - 0.
    pid = PIDController(kp=2.0, ki=3.0, kd=5.0, window=3)
    assert pid.step(1.0) == pytest.approx(2.0 + 3.0 / 3 + 5.0)
    assert pid.step(1.0) == pytest.approx(2.0 + 3.0 * 2 / 3 + 0.0)
    # Starting empty (the lateral PID): the first integral is the error itself, no derivative.
    empty = PIDController(kp=2.0, ki=3.0, kd=5.0, window=3, start_empty=True)
    assert empty.step(1.0) == pytest.approx(2.0 + 3.0)


def test_pid_state_is_per_instance():
    a = PIDController(1.0, 1.0, 1.0, window=4)
    b = PIDController(1.0, 1.0, 1.0, window=4)
    for _ in range(10):
        a.step(5.0)
    assert b.step(1.0) == PIDController(1.0, 1.0, 1.0, window=4).step(1.0)

    busy, idle = WaypointController(), WaypointController()
    for _ in range(10):
        busy.step(curve(+1.0), speed_waypoints(5.0), 1.0)
    assert idle.step(curve(-1.0), speed_waypoints(5.0), 1.0) == WaypointController().step(
        curve(-1.0), speed_waypoints(5.0), 1.0
    )


def test_stuck_recovery_creeps_after_800_stopped_frames():
    controller = WaypointController()
    for _ in range(800):
        control = controller.step(straight_path(), STOP, 0.0)
        assert control.brake == 1.0 and control.throttle == 0.0
    # Frame 801 stopped: creep. The car then moves, and the creep lasts 15 frames in all.
    creeping = [controller.step(straight_path(), STOP, 0.0)]
    creeping += [controller.step(straight_path(), STOP, 0.5) for _ in range(14)]
    assert all(c.throttle == 0.4 and c.brake == 0.0 for c in creeping)
    after = controller.step(straight_path(), STOP, 0.5)
    assert after.brake == 1.0 and after.throttle == 0.0


def test_creep_goes_on_while_the_car_stays_stopped():
    # SimLingo re-arms the creep on every frame the car is still stopped past the threshold.
    controller = WaypointController(ControllerConfig(stuck_frames=5))
    controls = [controller.step(straight_path(), STOP, 0.0) for _ in range(40)]
    assert all(c.brake == 1.0 for c in controls[:5])
    assert all(c.throttle == 0.4 and c.brake == 0.0 for c in controls[5:])


def test_resampled_path_is_evenly_spaced_from_the_ego_origin():
    dense = resample_path(np.array([[3.0, 0.0], [3.0, 0.0], [3.0, 4.0]]), 0.1)  # repeated point on purpose
    steps = np.linalg.norm(np.diff(np.concatenate([[[0.0, 0.0]], dense]), axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.1, atol=1e-9)
    assert len(dense) == 69  # 0.1 .. 6.9 m along 7 m
    np.testing.assert_allclose(dense[29], [3.0, 0.0], atol=1e-9)
    np.testing.assert_array_equal(resample_path(np.zeros((20, 2)), 0.1), [[0.0, 0.0]])


@pytest.mark.parametrize(
    "path, speed_wps, speed, message",
    [
        (np.zeros((20, 3)), speed_waypoints(5.0), 1.0, "path: expected shape (N, 2) with N >= 1, found (20, 3)"),
        (straight_path(), np.zeros((2, 2)), 1.0, "speed_waypoints: expected shape (N, 2) with N >= 3, found (2, 2)"),
        (straight_path(), np.full((10, 2), np.nan), 1.0, "speed_waypoints: expected finite values, found nan at [0, 0]"),
        (straight_path(), speed_waypoints(5.0), float("nan"), "speed_mps: expected a finite number, found nan"),
        (straight_path(), speed_waypoints(5.0), "fast", "speed_mps: expected a real number, found str"),
        (np.array([["a", "b"]]), speed_waypoints(5.0), 1.0, "path: expected real numbers, found dtype <U1"),
    ],
)
def test_bad_inputs_are_input_errors_that_say_what_was_expected(path, speed_wps, speed, message):
    with pytest.raises(InputError) as info:
        WaypointController().step(path, speed_wps, speed)
    assert str(info.value) == message


def test_a_rejected_frame_leaves_the_controller_state_untouched():
    controller = WaypointController()
    with pytest.raises(InputError):
        controller.step(curve(+1.0), speed_waypoints(5.0), float("inf"))
    assert controller.step(curve(+1.0), speed_waypoints(5.0), 1.0) == WaypointController().step(
        curve(+1.0), speed_waypoints(5.0), 1.0
    )


def test_controller_imports_without_torch():
    code = "import sys; sys.modules['torch'] = None; import rtvla_edge.runtime.controller"
    subprocess.run([sys.executable, "-c", code], check=True)
