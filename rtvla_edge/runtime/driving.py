"""The driving runner: raw camera frame + ego state -> a `Plan`, on one verified bundle (torch-free).

    frame (H, W, 3|4) uint8 BGR(A) --Preprocessor--> image (1, h, w, 3) uint8 RGB --+
    speed, m/s --checked--> speed (1, 1) float32 ------------------------------------+--> driving.onnx
    target_points (2, 2), m, ego frame --checked--> target_points (1, 2, 2) float32 -+        |
                        path (20, 2), speed_waypoints (10, 2), visual_tokens (N, D) <--------+

Every thread that calls `step` gets its own lane: a Preprocessor, the three input buffers and the
three output buffers, all bound once to an onnxruntime IO binding. A step writes the frame into the
lane's buffers and runs the binding: nothing the size of an image is allocated per frame, and the
graph writes its outputs straight into the lane's buffers instead of into fresh arrays that
`session.run` would copy out (measured, 2-core EPYC, one intra-op thread: 0.45 ms a frame less on
rtvla-small, whose visual tokens are 768 kB; 6 us on the tiny test model).

Why lanes rather than one lock: the bound buffers are what the graph reads, so a lock would be held
across `run` and serialise inference itself, while onnxruntime's `run` is thread-safe. Measured on
the tiny bundle, 2 threads stepping at once (one intra-op thread each): lanes 1,570-1,950 steps/s,
one lock around the step 1,270-1,390, a lock around a shared Preprocessor (plus a copy of its
output) 1,220-1,450. A lane costs its buffers per thread: about 1.5 MB for rtvla-small.
"""

from __future__ import annotations

import math
import numbers
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from rtvla_edge.core.errors import BundleError, InputError
from rtvla_edge.runtime.checks import count, positive_number
from rtvla_edge.runtime.denormals import flush_denormals_on_this_thread
from rtvla_edge.runtime.manifest import Bundle, GraphInfo, as_bundle
from rtvla_edge.runtime.preprocess import Preprocessor
from rtvla_edge.runtime.session import SessionConfig, open_graph

# A speed above this is a sensor fault or a unit error (mm/s, cm/s), not driving: 100 m/s is
# 360 km/h, far above road traffic. It cannot catch km/h passed as m/s below 100, which is why
# the argument's name and every message say m/s.
MAX_SPEED_MPS = 100.0

# Target points are the next route points in the ego frame, some metres to tens of metres ahead.
# One farther than 1 km is a frame error, not a route: world or map coordinates passed as ego ones
# (UTM eastings are 1e5-1e6 m), or a GNSS fix in degrees scaled wrongly.
MAX_TARGET_DISTANCE_M = 1000.0

# A predicted waypoint farther than this is not a plan: the model emits 20 path points 1 m apart and
# 10 speed waypoints over 2.5 s (at most 250 m at MAX_SPEED_MPS). Beyond it, weights or inputs are
# broken (overflow, a wrong unit), and `Plan.output_error` says so instead of passing it on.
MAX_WAYPOINT_DISTANCE_M = 1000.0

DRIVING_INPUTS = {"image": "uint8", "speed": "float32", "target_points": "float32"}
DRIVING_OUTPUTS = ("path", "speed_waypoints", "visual_tokens")

# Percentiles cover the most recent steps only, so a runner that drives for hours keeps a fixed
# footprint: 10,000 steps are 8 minutes at CARLA's 20 Hz.
DEFAULT_STATS_WINDOW = 10_000


@dataclass(frozen=True)
class Plan:
    """One frame's prediction. Arrays are read-only copies the runner never touches again."""

    frame_id: int  # 0, 1, 2, ... in the order steps finished; warm-up runs have none
    path: np.ndarray  # (20, 2) float32, metres, ego frame (x forward, y right), 1 m apart
    speed_waypoints: np.ndarray  # (10, 2) float32, metres, ego frame: positions every 0.25 s
    latency_ms: float  # the whole step: input checks, preprocessing, inference, output copies
    inference_ms: float  # the graph run alone
    deadline_missed: bool  # latency_ms > the runner's deadline_ms
    visual_tokens: np.ndarray | None = None  # (N, D) float32 V^S, only with keep_visual_tokens=True
    # None when path and speed waypoints are finite and within MAX_WAYPOINT_DISTANCE_M; otherwise what
    # is wrong with them. A plan with an output_error must not be driven on (the CARLA agent brakes).
    output_error: str | None = None

    @property
    def ok(self) -> bool:
        return self.output_error is None


@dataclass(frozen=True)
class LatencySummary:
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float
    mean_ms: float

    @classmethod
    def of(cls, values: np.ndarray) -> "LatencySummary":
        p50, p90, p99 = np.percentile(values, (50, 90, 99))
        return cls(float(p50), float(p90), float(p99), float(values.max()), float(values.mean()))


@dataclass(frozen=True)
class RunnerStats:
    steps: int  # since warm-up
    window: int  # how many of the most recent steps the summaries cover
    deadline_ms: float
    deadline_misses: int  # over all `steps`
    latency: LatencySummary | None  # None before the first step
    inference: LatencySummary | None


class StepLog:
    """Frame ids and a bounded, preallocated ring of (latency, inference) times; thread-safe."""

    def __init__(self, window: int, deadline_ms: float):
        self.deadline_ms = deadline_ms
        self._times = np.zeros((window, 2), np.float64)
        self._steps = 0
        self._misses = 0
        self._lock = threading.Lock()

    def record(self, latency_ms: float, inference_ms: float) -> tuple[int, bool]:
        """-> (frame id, deadline missed)."""
        missed = latency_ms > self.deadline_ms
        with self._lock:
            frame_id = self._steps
            self._times[frame_id % len(self._times)] = (latency_ms, inference_ms)
            self._steps += 1
            self._misses += missed
        return frame_id, missed

    def stats(self) -> RunnerStats:
        with self._lock:
            steps, misses = self._steps, self._misses
            times = self._times[: min(steps, len(self._times))].copy()
        return RunnerStats(
            steps=steps, window=len(times), deadline_ms=self.deadline_ms, deadline_misses=misses,
            latency=LatencySummary.of(times[:, 0]) if len(times) else None,
            inference=LatencySummary.of(times[:, 1]) if len(times) else None,
        )


class Lane:
    """One thread's preprocessor and graph buffers, bound once to an IO binding of the session."""

    def __init__(self, session, graph: GraphInfo, preprocess: dict):
        self.preprocessor = Preprocessor(preprocess)
        self.speed = np.zeros((1, 1), np.float32)
        self.target_points = np.zeros((1, 2, 2), np.float32)
        self.outputs = {name: np.zeros(batch_one(graph, name), np.float32) for name in DRIVING_OUTPUTS}
        self.binding = session.io_binding()
        # The Preprocessor returns the same (1, h, w, 3) buffer on every call, so it is bound once.
        self.image = self.preprocessor(np.zeros((2, 2, 3), np.uint8))
        for name, array in (("image", self.image), ("speed", self.speed), ("target_points", self.target_points)):
            bind_input(self.binding, name, array)
        for name, array in self.outputs.items():
            self.binding.bind_output(name, "cpu", 0, array.dtype, array.shape, array.ctypes.data)

    def load(self, frame: np.ndarray, speed: object, target_points: object) -> None:
        """Check the inputs and write them into the bound buffers (cheapest checks first)."""
        self.speed[0, 0] = check_speed(speed)
        np.copyto(self.target_points[0], check_target_points(target_points), casting="unsafe")
        image = self.preprocessor(frame)
        if image is not self.image:  # a Preprocessor that reallocated: never run on a stale frame
            self.image = image
            bind_input(self.binding, "image", image)


def bind_input(binding, name: str, array: np.ndarray) -> None:
    binding.bind_input(name, "cpu", 0, array.dtype, array.shape, array.ctypes.data)


class DrivingRunner:
    """Runs a bundle's driving graph frame by frame, with checked inputs, checked outputs and timing.

    bundle: a bundle directory, or a Bundle from `open_bundle` (e.g. one shared with a LanguageRunner).
    trusted_keys: Ed25519 public keys (runtime.signature); when given, a bundle not signed by one of
        them is refused with a SignatureError.
    providers: "cpu", "cuda", "tensorrt" (or onnxruntime names), in priority order. A requested
        provider that is missing or did not load is a ProviderError, or with allow_downgrade=True a
        logged downgrade recorded in `status`.
    threads: onnxruntime intra-op threads; None = the machine's physical cores.
    deadline_ms: a step slower than this is flagged in its Plan and counted in `stats()`.
    warmup: graph runs on a blank camera frame before the first step, never in the statistics
        (the first runs pay for memory-arena growth and kernel selection).
    session_config: the remaining session options (spinning, provider options, profiling); its
        providers, allow_downgrade and threads must stay at their defaults, since this runner's own
        arguments set them.
    """

    def __init__(self, bundle: str | Path | Bundle, *, providers: tuple[str, ...] | str = ("cpu",),
                 allow_downgrade: bool = False, threads: int | None = None, deadline_ms: float = 50.0,
                 warmup: int = 3, session_config: SessionConfig | None = None,
                 stats_window: int = DEFAULT_STATS_WINDOW, trusted_keys=None):
        positive_number("deadline_ms", deadline_ms)
        count("warmup", warmup, minimum=0)
        count("stats_window", stats_window, minimum=1)
        self.session_config = merge_session_config(session_config, providers, allow_downgrade, threads)
        self.bundle: Bundle = as_bundle(bundle, trusted_keys)  # hashes (and signature) before any graph loads
        self.graph = driving_graph(self.bundle)
        self.session, self.status = open_graph(self.bundle, "driving", self.session_config)  # its I/O as the manifest's
        self.deadline_ms = float(deadline_ms)
        self._log = StepLog(stats_window, self.deadline_ms)
        self._local = threading.local()
        self._warm_up(warmup)

    def step(self, frame: np.ndarray, speed: float, target_points, *, keep_visual_tokens: bool = False) -> Plan:
        """One camera frame (any size, BGR or BGRA uint8), ego speed in m/s >= 0, and the next two
        route target points (2, 2) in metres, ego frame -> the Plan. Safe to call from many threads."""
        start = time.perf_counter()
        lane = self._lane()
        lane.load(frame, speed, target_points)
        run_start = time.perf_counter()
        self.session.run_with_iobinding(lane.binding)
        inference_ms = (time.perf_counter() - run_start) * 1e3
        path = read_only_copy(lane.outputs["path"][0])
        speed_waypoints = read_only_copy(lane.outputs["speed_waypoints"][0])
        visual_tokens = read_only_copy(lane.outputs["visual_tokens"][0]) if keep_visual_tokens else None
        output_error = check_waypoints(path, speed_waypoints)
        latency_ms = (time.perf_counter() - start) * 1e3
        frame_id, missed = self._log.record(latency_ms, inference_ms)
        return Plan(frame_id, path, speed_waypoints, latency_ms, inference_ms, missed, visual_tokens, output_error)

    def stats(self) -> RunnerStats:
        return self._log.stats()

    def _lane(self) -> Lane:
        lane = getattr(self._local, "lane", None)
        if lane is None:  # the first step on this thread
            flush_denormals_on_this_thread()
            lane = self._local.lane = Lane(self.session, self.graph, self.bundle.config["preprocess"])
        return lane

    def _warm_up(self, runs: int) -> None:
        camera = self.bundle.manifest["camera"]
        frame = np.zeros((camera["height"], camera["width"], 4), np.uint8)  # CARLA's BGRA
        lane = self._lane()
        for _ in range(runs):
            lane.load(frame, 0.0, [[10.0, 0.0], [20.0, 0.0]])
            self.session.run_with_iobinding(lane.binding)


def check_waypoints(path: np.ndarray, speed_waypoints: np.ndarray) -> str | None:
    """What is wrong with a step's outputs, or None. Two reductions over 60 floats: ~2 us a frame."""
    for name, points in (("path", path), ("speed_waypoints", speed_waypoints)):
        largest = float(np.abs(points).max())  # NaN propagates through max
        if not math.isfinite(largest):
            return f"{name}: the graph produced non-finite values ({int((~np.isfinite(points)).sum())} of {points.size})"
        if largest > MAX_WAYPOINT_DISTANCE_M:
            return (f"{name}: the graph produced a point {largest:.4g} m from the ego vehicle, beyond the "
                    f"{MAX_WAYPOINT_DISTANCE_M:g} m any plan lies within")
    return None


def check_speed(value: object) -> float:
    """Ego speed in m/s: a real number (or a one-element array), finite, 0 <= v <= MAX_SPEED_MPS."""
    if isinstance(value, np.ndarray):
        if value.shape not in ((), (1,), (1, 1)):
            raise InputError(f"speed: expected a number in m/s or an array of shape (), (1,) or (1, 1), "
                             f"found an array of shape {value.shape}")
        if value.dtype.kind not in "iuf":
            raise InputError(f"speed: expected a real number in m/s, found an array of dtype {value.dtype}")
        value = value.item()
    elif isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"speed: expected a real number in m/s, found {type(value).__name__}")
    speed = float(value)
    if not math.isfinite(speed):
        raise InputError(f"speed: expected a finite number in m/s, found {speed}")
    if speed < 0:
        raise InputError(f"speed: expected a speed >= 0 m/s, found {speed}")
    if speed > MAX_SPEED_MPS:
        raise InputError(f"speed: expected at most {MAX_SPEED_MPS:g} m/s, found {speed:g} m/s "
                         f"(the runner takes m/s; is this another unit?)")
    return speed


def check_target_points(value: object) -> np.ndarray:
    """The next two route points, (2, 2) metres in the ego frame, each within MAX_TARGET_DISTANCE_M."""
    if isinstance(value, (list, tuple)):
        try:
            value = np.asarray(value)
        except ValueError as exc:  # ragged nesting
            raise InputError(
                f"target_points: expected a (2, 2) array of numbers, found a ragged sequence ({exc})") from None
    if not isinstance(value, np.ndarray):
        raise InputError(
            f"target_points: expected a (2, 2) array of (x, y) points in metres, found {type(value).__name__}")
    if value.dtype.kind not in "iuf":
        raise InputError(f"target_points: expected real numbers, found dtype {value.dtype}")
    if value.shape != (2, 2):
        raise InputError(f"target_points: expected shape (2, 2), two (x, y) points in metres, found {value.shape}")
    if not np.isfinite(value).all():
        raise InputError(f"target_points: expected finite values, found {value.tolist()}")
    distance = float(np.hypot(value[:, 0], value[:, 1]).max())
    if distance > MAX_TARGET_DISTANCE_M:
        raise InputError(
            f"target_points: expected points within {MAX_TARGET_DISTANCE_M:g} m of the ego vehicle, found one "
            f"{distance:.4g} m away in {value.tolist()} (ego frame, metres: world coordinates?)"
        )
    return value


def merge_session_config(base: SessionConfig | None, providers, allow_downgrade: bool,
                         threads: int | None) -> SessionConfig:
    """The runner's provider policy and threads on top of `base`; a conflict is an error, not a pick."""
    base = SessionConfig() if base is None else base
    defaults = SessionConfig()
    moved = [name for name in ("providers", "allow_downgrade", "threads")
             if getattr(base, name) != getattr(defaults, name)]
    if moved:
        raise InputError(f"session_config: {moved} must be passed to DrivingRunner itself, not in session_config "
                         f"(found {[getattr(base, name) for name in moved]})")
    if threads is not None:
        count("threads", threads, minimum=1)
    return replace(base, providers=providers, allow_downgrade=allow_downgrade, threads=threads)


def driving_graph(bundle: Bundle) -> GraphInfo:
    """The manifest's driving graph, checked against what this runner feeds and reads."""
    graph = bundle.graphs.get("driving")
    if graph is None:
        raise BundleError(f"bundle {bundle.root}: has no driving graph (graphs: {sorted(bundle.graphs)})")
    found = {t.name: t.dtype for t in graph.inputs}
    if found != DRIVING_INPUTS:
        raise BundleError(f"bundle {bundle.root}: driving graph inputs are {found}, expected {DRIVING_INPUTS}")
    h, w = bundle.config["preprocess"]["resize_hw"]
    image = tuple(graph.input("image").shape[1:])
    if image != (h, w, 3):
        raise BundleError(f"bundle {bundle.root}: driving image input is {image}, but preprocessing makes {(h, w, 3)}")
    missing = set(DRIVING_OUTPUTS) - {t.name for t in graph.outputs}
    if missing:
        raise BundleError(f"bundle {bundle.root}: driving graph lacks outputs {sorted(missing)}")
    for name in DRIVING_OUTPUTS:
        batch_one(graph, name)
    return graph


def batch_one(graph: GraphInfo, name: str) -> tuple[int, ...]:
    """An output's shape at batch 1; every other dim must be fixed, or buffers cannot be preallocated."""
    batch, *rest = graph.output(name).shape
    if not all(isinstance(d, int) for d in rest):
        raise BundleError(f"driving graph output {name}: expected fixed dims after the batch, found {rest}")
    return (1, *rest)


def read_only_copy(array: np.ndarray) -> np.ndarray:
    copy = array.copy()
    copy.flags.writeable = False
    return copy
