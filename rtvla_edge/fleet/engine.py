"""Where a fleet job's batches run: in this process (`local`) or on Ray Data (`ray`), with one worker class.

A job is a list of items (dicts of plain values), a worker class and its constructor arguments.
The worker class is ordinary Python with no Ray in it: `Worker(threads=T, **kwargs)` opens what it
needs once (onnxruntime sessions, a teacher), and `worker(batch)` maps a batch (a dict of numpy
columns, one row per item) to a batch of results. The two engines differ only in who calls it:

    local  one worker in this process, fed the items in order, `batch_size` at a time
    ray    `Dataset.map_batches(Worker, compute=ActorPoolStrategy(size=workers), num_cpus=T)`:
           `workers` actors, each constructed once, each holding T CPUs; results stream back to
           this process (`iter_batches`), which alone writes them

so a run's rows are the same on either engine (tests/fleet) and the local engine needs no Ray.

Fault tolerance on Ray is Ray's: an actor that dies (OOM kill, a node lost, `ray.kill`) is
restarted (`max_restarts=-1`: as often as needed) and the batch it held is retried on a live actor
(`max_task_retries`). The retries are bounded: a batch that kills every worker it touches would
otherwise loop forever. Nothing is written from a worker, so a batch retried after a partial run
cannot leave half its rows behind; the writer drops any row it already holds (`results.py`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from rtvla_edge.core.errors import EngineUnavailableError, FleetError, RtvlaError

ENGINES = ("local", "ray")
RAY_REQUIREMENT = 'pip install "rtvla-edge[fleet]"  (ray[data] >= 2.60, < 3)'
MAX_TASK_RETRIES = 3  # per batch, after its actor died; a batch that fails this often ends the run
Batch = dict[str, np.ndarray]


@dataclass(frozen=True)
class EngineOptions:
    engine: str = "local"  # "local" or "ray"
    address: str | None = None  # ray: "auto" or "HOST:PORT" of a running cluster; None starts one here
    workers: int = 1  # ray: actors; local: always 1
    threads: int = 1  # intra-op threads per worker = the CPUs each Ray actor reserves
    batch_size: int = 4  # items per call of the worker (and per Ray block)

    def check(self) -> "EngineOptions":
        if self.engine not in ENGINES:
            raise FleetError(f"--engine: expected one of {list(ENGINES)}, found {self.engine!r}")
        for name in ("workers", "threads", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise FleetError(f"{name}: expected an int >= 1, found {value!r}")
        if self.engine == "local" and self.workers != 1:
            raise FleetError(f"--workers {self.workers}: the local engine runs one worker in this process; "
                             f"use --engine ray for more")
        if self.engine == "local" and self.address is not None:
            raise FleetError("--address: only with --engine ray")
        if self.engine == "ray":
            import_ray()  # before any work, even a run with nothing left to do
        return self


def run_batches(items: list[dict], worker_cls: type, worker_kwargs: dict, options: EngineOptions,
                progress: Callable[[str], None] | None = None) -> Iterator[Batch]:
    """Results of `worker_cls` over `items`, batch by batch, in completion order (ray) or item order (local)."""
    options.check()
    if not items:
        return iter(())
    if options.engine == "local":
        return _local(items, worker_cls, worker_kwargs, options)
    return _ray(items, worker_cls, worker_kwargs, options, progress)


def to_batch(items: list[dict]) -> Batch:
    """Items -> a dict of numpy columns, as Ray Data hands a batch to `map_batches` (batch_format="numpy")."""
    return {key: np.array([item[key] for item in items]) for key in items[0]}


def _local(items, worker_cls, worker_kwargs, options: EngineOptions) -> Iterator[Batch]:
    worker = worker_cls(threads=options.threads, **worker_kwargs)
    for start in range(0, len(items), options.batch_size):
        yield worker(to_batch(items[start:start + options.batch_size]))


def import_ray():
    """Ray and Ray Data, or a typed error saying how to get them (the `fleet` extra)."""
    try:
        import ray
        import ray.data  # noqa: F401  (Ray Data is a separate extra of Ray's)
    except ImportError as exc:
        raise EngineUnavailableError(f"--engine ray needs Ray Data, which is not installed here ({exc.name or exc}): "
                                     f"{RAY_REQUIREMENT}; or run with --engine local") from None
    return ray


def _ray(items, worker_cls, worker_kwargs, options: EngineOptions, progress) -> Iterator[Batch]:
    ray = import_ray()
    started = _connect(ray, options.address)
    try:
        _check_capacity(ray, options)
        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = False  # our summary says what happened; Ray's bars would fill stderr
        dataset = ray.data.from_items(items, override_num_blocks=math.ceil(len(items) / options.batch_size))
        with warnings.catch_warnings():
            # Ray 2.60-2.63 take max_restarts/max_task_retries only as `ray_remote_args` and warn that
            # those go away in 2.64 (pyproject pins below it); the warning says nothing to our users.
            warnings.filterwarnings("ignore", message="`ray_remote_args` is deprecated")
            mapped = _map(ray, dataset, worker_cls, worker_kwargs, options)
        if progress:
            progress(f"ray: {len(items)} items on {options.workers} worker(s) x {options.threads} thread(s), "
                     f"cluster {ray.cluster_resources().get('CPU', 0):g} CPUs")
        try:
            yield from mapped.iter_batches(batch_size=None, batch_format="numpy")
        except ray.exceptions.RayError as exc:
            raise _unwrap(exc) from None
    finally:
        if started:
            ray.shutdown()


def _map(ray, dataset, worker_cls, worker_kwargs, options: EngineOptions):
    return dataset.map_batches(
        worker_cls,
        fn_constructor_kwargs={"threads": options.threads, **worker_kwargs},
        batch_size=options.batch_size,
        batch_format="numpy",
        compute=ray.data.ActorPoolStrategy(size=options.workers),
        num_cpus=options.threads,
        max_restarts=-1,
        max_task_retries=MAX_TASK_RETRIES,
    )


def _connect(ray, address: str | None) -> bool:
    """Join the running Ray (a test's, or --address's cluster), or start one on this machine; True if started."""
    if ray.is_initialized():
        return False
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at --address {address}" if address else "a local Ray instance"
        raise EngineUnavailableError(f"could not start or reach {where}: {exc}") from None
    return True


def _check_capacity(ray, options: EngineOptions) -> None:
    """An actor pool larger than the cluster would wait for CPUs that never come: say so instead."""
    cpus = ray.cluster_resources().get("CPU", 0)
    wanted = options.workers * options.threads
    if wanted > cpus:
        raise FleetError(f"--workers {options.workers} x --threads-per-worker {options.threads} = {wanted} CPUs, "
                         f"but the Ray cluster has {cpus:g}; ask for fewer or add nodes (ray start --address ...)")


def _unwrap(exc: BaseException) -> RtvlaError:
    """A Ray failure as one of ours: the worker's own RtvlaError when one caused it, else a FleetError."""
    seen = exc
    while seen is not None:
        if isinstance(seen, RtvlaError):
            return seen
        seen = getattr(seen, "cause", None) or seen.__cause__
    first_line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return FleetError(f"the Ray job failed after its retries: {type(exc).__name__}: {first_line}")
