"""DrivingRunner: parity with torch on raw frames, input checks, provider policy, threads, memory, deadlines."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import onnxruntime as ort
import psutil
import pytest

from rtvla_edge.core.errors import InputError, ProviderError
from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.runtime.driving import DrivingRunner, Plan
from rtvla_edge.runtime.preprocess import Preprocessor
from rtvla_edge.runtime.session import SessionConfig

TARGETS = [[10.0, 0.5], [22.0, -1.0]]


@pytest.fixture(scope="module")
def runner(tiny_bundle):
    return DrivingRunner(tiny_bundle, threads=2)


@pytest.fixture(scope="module")
def reference_model(tiny_ckpt):
    from rtvla_edge.models.checkpoint import load_checkpoint

    return load_checkpoint(tiny_ckpt).model


def raw_inputs(seed: int) -> tuple[np.ndarray, float, np.ndarray]:
    """A raw camera frame (CARLA's BGRA 1024x512, or BGR at other sizes) and its ego state."""
    shapes = [(512, 1024), (720, 1280), (300, 500), (64, 96)]
    h, w = shapes[seed % len(shapes)]
    frame = synthetic_frame(seed, width=w, height=h)
    if seed % 2 == 0:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2BGRA)
    speed, targets = ego_state(seed)
    return frame, float(speed[0]), targets


def test_plan_equals_the_torch_reference_on_raw_frames(runner, reference_model):
    """The same raw frames through the runner and, preprocessed by the same Preprocessor, through
    torch; held to the bundle's own parity tolerance (fp32: atol 1e-4, rtol 1e-3)."""
    import torch

    tol = runner.bundle.manifest["parity"]["tolerance"]
    preprocess = Preprocessor(runner.bundle.config["preprocess"])
    for seed in range(6):
        frame, speed, targets = raw_inputs(seed)
        plan = runner.step(frame, speed, targets, keep_visual_tokens=True)
        with torch.no_grad():
            expected = reference_model(
                torch.from_numpy(preprocess(frame).copy()),
                torch.tensor([[speed]], dtype=torch.float32),
                torch.from_numpy(targets[None].astype(np.float32)),
            )
        for name in ("path", "speed_waypoints", "visual_tokens"):
            np.testing.assert_allclose(getattr(plan, name), expected[name][0].numpy(), **tol,
                                       err_msg=f"{name}, seed {seed}")


def test_plan_shapes_units_and_read_only_arrays(runner):
    frame, speed, targets = raw_inputs(0)
    plan = runner.step(frame, speed, targets)
    assert isinstance(plan, Plan)
    assert plan.path.shape == (20, 2) and plan.path.dtype == np.float32
    assert plan.speed_waypoints.shape == (10, 2)
    assert plan.visual_tokens is None  # only on request
    assert 0 < plan.inference_ms <= plan.latency_ms
    with pytest.raises(ValueError, match="read-only"):
        plan.path[0, 0] = 1.0


def test_frame_ids_count_steps_and_warmup_stays_out_of_the_stats(tiny_bundle):
    runner = DrivingRunner(tiny_bundle, threads=1, warmup=5, stats_window=4)
    assert runner.stats().steps == 0 and runner.stats().latency is None
    frame, speed, targets = raw_inputs(1)
    ids = [runner.step(frame, speed, targets).frame_id for _ in range(6)]
    assert ids == list(range(6))
    stats = runner.stats()
    assert (stats.steps, stats.window, stats.deadline_misses) == (6, 4, 0)
    latency = stats.latency
    assert 0 < latency.p50_ms <= latency.p90_ms <= latency.p99_ms <= latency.max_ms
    assert stats.inference.max_ms <= latency.max_ms


FRAME = np.zeros((512, 1024, 4), np.uint8)


def assert_refused(runner, message: str, frame=FRAME, speed=1.0, targets=TARGETS) -> None:
    steps = runner.stats().steps
    with pytest.raises(InputError) as info:
        runner.step(frame, speed, targets)
    assert message in str(info.value)
    assert runner.stats().steps == steps  # a refused frame gets no frame id and no statistics


@pytest.mark.parametrize("frame, message", [
    ([[0, 0, 0]], "frame: expected a numpy uint8 array (H, W, 3|4), found list"),
    (FRAME.astype(np.float32), "frame: expected dtype uint8, found float32"),
    (FRAME[..., 0], "frame: expected shape (H, W, 3) BGR or (H, W, 4) BGRA, found (512, 1024)"),
    (FRAME[..., :2], "frame: expected shape (H, W, 3) BGR or (H, W, 4) BGRA, found (512, 1024, 2)"),
    (FRAME[:0], "frame: expected at least 2x2 pixels, found an empty or degenerate (0, 1024, 4)"),
])
def test_bad_frames_are_typed_errors(runner, frame, message):
    assert_refused(runner, message, frame=frame)


@pytest.mark.parametrize("speed, message", [
    ("5", "speed: expected a real number in m/s, found str"),
    (True, "speed: expected a real number in m/s, found bool"),
    (np.ones((2,)), "speed: expected a number in m/s or an array of shape (), (1,) or (1, 1), "
                    "found an array of shape (2,)"),
    (float("nan"), "speed: expected a finite number in m/s, found nan"),
    (float("inf"), "speed: expected a finite number in m/s, found inf"),
    (-0.5, "speed: expected a speed >= 0 m/s, found -0.5"),
    (120.0, "speed: expected at most 100 m/s, found 120 m/s"),
])
def test_bad_speeds_are_typed_errors(runner, speed, message):
    assert_refused(runner, message, speed=speed)


@pytest.mark.parametrize("targets, message", [
    (None, "target_points: expected a (2, 2) array of (x, y) points in metres, found NoneType"),
    ([[1, 2], [3]], "target_points: expected a (2, 2) array of numbers, found a ragged sequence"),
    (np.array([["a", "b"], ["c", "d"]]), "target_points: expected real numbers, found dtype <U1"),
    (np.zeros((1, 2, 2)), "target_points: expected shape (2, 2), two (x, y) points in metres, found (1, 2, 2)"),
    ([[1.0, float("nan")], [2.0, 0.0]], "target_points: expected finite values, found [[1.0, nan], [2.0, 0.0]]"),
    ([[1.0, 0.0], [float("-inf"), 0.0]], "target_points: expected finite values"),
    ([[10.0, 0.0], [5e5, 4e6]], "target_points: expected points within 1000 m of the ego vehicle, "
                                "found one 4.031e+06 m away"),
])
def test_bad_target_points_are_typed_errors(runner, targets, message):
    assert_refused(runner, message, targets=targets)


def test_speed_and_targets_accept_numpy_scalars_and_small_arrays(runner):
    frame, _, targets = raw_inputs(2)
    plans = [runner.step(frame, speed, t) for speed, t in (
        (3.0, targets), (np.float32(3.0), targets.astype(np.float64)), (np.array([3.0]), targets.tolist()),
        (np.array([[3]], np.int64), tuple(map(tuple, targets))),
    )]
    for plan in plans[1:]:
        np.testing.assert_array_equal(plan.path, plans[0].path)


@pytest.mark.parametrize("kwargs, message", [
    ({"deadline_ms": 0}, "deadline_ms: expected a number > 0, found 0"),
    ({"deadline_ms": float("nan")}, "deadline_ms: expected a finite number, found nan"),
    ({"warmup": -1}, "warmup: expected an int >= 0, found -1"),
    ({"threads": 0}, "threads: expected an int >= 1, found 0"),
    ({"session_config": SessionConfig(providers=("cuda",))},
     "session_config: ['providers'] must be passed to DrivingRunner itself"),
])
def test_bad_runner_options_are_typed_errors(tiny_bundle, kwargs, message):
    with pytest.raises(InputError) as info:
        DrivingRunner(tiny_bundle, **kwargs)
    assert message in str(info.value)


cuda_present = "CUDAExecutionProvider" in ort.get_available_providers()


@pytest.mark.skipif(cuda_present, reason="this onnxruntime has CUDA: a missing-provider error cannot be provoked")
def test_cuda_on_a_cpu_only_onnxruntime_is_an_error_listing_what_is_available(tiny_bundle):
    with pytest.raises(ProviderError) as info:
        DrivingRunner(tiny_bundle, providers="cuda")
    message = str(info.value)
    assert "['CUDAExecutionProvider'] requested but not in this onnxruntime" in message
    assert str(ort.get_available_providers()) in message


@pytest.mark.skipif(cuda_present, reason="this onnxruntime has CUDA: a downgrade cannot be provoked")
def test_allowed_downgrade_runs_on_cpu_and_says_so(tiny_bundle, caplog):
    runner = DrivingRunner(tiny_bundle, providers=("cuda",), allow_downgrade=True, threads=1, warmup=1)
    assert runner.status.downgraded
    assert runner.status.in_use == ("CPUExecutionProvider",)
    assert "CUDAExecutionProvider" in runner.status.reason and "did not load" in runner.status.reason
    assert "provider downgrade" in caplog.text
    frame, speed, targets = raw_inputs(0)
    assert runner.step(frame, speed, targets).path.shape == (20, 2)


def test_concurrent_steps_equal_serial_ones_exactly(tiny_bundle):
    runner = DrivingRunner(tiny_bundle, threads=2)
    inputs = [raw_inputs(seed) for seed in range(100)]
    serial = [runner.step(*args, keep_visual_tokens=True) for args in inputs]
    results: dict[int, list[Plan]] = {}
    start = threading.Barrier(8)

    def worker(index: int) -> None:
        start.wait()  # all eight threads step at once
        order = inputs[index:] + inputs[:index]  # each thread at a different frame at any moment
        plans = [runner.step(*args, keep_visual_tokens=True) for args in order]
        results[index] = plans[len(inputs) - index:] + plans[:len(inputs) - index]

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for plans in results.values():
        for got, want in zip(plans, serial):
            for name in ("path", "speed_waypoints", "visual_tokens"):
                np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    frame_ids = sorted(plan.frame_id for plans in results.values() for plan in plans)
    assert frame_ids == list(range(100, 900))  # unique and gap-free across threads


def test_two_thousand_steps_do_not_grow_memory(tiny_bundle):
    """Measured on the tiny bundle: growth after warm-up is ~0 MB (pages already touched); 20 MB
    catches a leak of 10 kB per step, far less than one leaked frame (1024x512x4 = 2 MB)."""
    runner = DrivingRunner(tiny_bundle, threads=2)
    frame, speed, targets = raw_inputs(0)
    for _ in range(200):  # lanes, arena and allocator caches settle
        runner.step(frame, speed, targets)
    process = psutil.Process()
    before = process.memory_info().rss
    start = time.perf_counter()
    for _ in range(2000):
        runner.step(frame, speed, targets)
    growth_mb = (process.memory_info().rss - before) / 2**20
    assert growth_mb < 20, f"RSS grew {growth_mb:.1f} MB over 2,000 steps"
    assert time.perf_counter() - start < 30


def test_deadline_flags_every_step_or_none(tiny_bundle):
    frame, speed, targets = raw_inputs(0)
    strict = DrivingRunner(tiny_bundle, threads=1, deadline_ms=0.0001, warmup=1)
    assert all(strict.step(frame, speed, targets).deadline_missed for _ in range(20))
    assert strict.stats().deadline_misses == 20
    relaxed = DrivingRunner(tiny_bundle, threads=1, deadline_ms=10_000, warmup=1)
    assert not any(relaxed.step(frame, speed, targets).deadline_missed for _ in range(20))
    assert relaxed.stats().deadline_misses == 0
