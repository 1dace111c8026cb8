"""Running one generated input through one loader, measured: the outcome, the seconds, the peak memory.

The property every loader must hold: an input is accepted, or refused with the project's typed error
(an `RtvlaError`), within BOUND_S seconds of CPU and BOUND_MB of memory. CPU time (this process's,
all its threads) is the bound rather than wall time because the machines this runs on are shared:
wall time is recorded too, and includes whatever else ran. Memory is the process's peak resident
set during the call over what it held before (Linux: /proc/self/clear_refs resets the peak, VmHWM
reads it), so it counts what opencv, numpy or gguf allocate in C as well as Python. The cyclic
garbage collector is off during the call: after thousands of inputs the harness's own heap (what
Hypothesis keeps of each) is what a collection would walk, and its pause is not the loader's cost
(the loader's garbage is collected after the call; keeping it meanwhile can only raise the peak).
"""

from __future__ import annotations

import gc
import re
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from rtvla_edge.core.errors import RtvlaError
from tests.fuzz import import_loaders, loaders

BOUND_S = 1.0
BOUND_MB = 100.0
ALL = [*loaders.LOADERS, *import_loaders.LOADERS]
BY_NAME = {loader.name: loader for loader in ALL}


def _status_kb(name: str) -> int:
    with open("/proc/self/status") as f:
        return int(re.search(rf"^{name}:\s+(\d+) kB", f.read(), re.M).group(1))


@dataclass(frozen=True)
class Outcome:
    result: str  # "accepted", the RtvlaError subclass's name, or "untyped <type>: message"
    seconds: float  # wall
    cpu_seconds: float
    megabytes: float

    @property
    def untyped(self) -> bool:
        return self.result.startswith("untyped")


def run_one(loader: loaders.Loader, root: Path, target: Path, data: bytes) -> Outcome:
    """Write `data` as the loader's file, call the loader on its workspace, classify and measure."""
    target.write_bytes(data)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # the peak resident set starts again from what is resident now
    before = _status_kb("VmRSS")
    gc.disable()
    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        loader.load(root)
        result = "accepted"
    except RtvlaError as exc:
        result = type(exc).__name__
    except Exception as exc:  # noqa: BLE001  what the property forbids, recorded to be reported
        result = f"untyped {type(exc).__name__}: {str(exc)[:200]}"
    finally:
        seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
        gc.enable()
    return Outcome(result, seconds, cpu_seconds, (_status_kb("VmHWM") - before) / 1024)


@dataclass
class Tally:
    """A loader's outcomes over a run: counts by result, the worst seconds and megabytes."""

    examples: int = 0
    results: Counter = field(default_factory=Counter)
    max_seconds: float = 0.0
    max_cpu_seconds: float = 0.0
    max_megabytes: float = 0.0
    untyped: list[str] = field(default_factory=list)

    def add(self, outcome: Outcome) -> None:
        self.examples += 1
        self.results["untyped" if outcome.untyped else outcome.result] += 1
        self.max_seconds = max(self.max_seconds, outcome.seconds)
        self.max_cpu_seconds = max(self.max_cpu_seconds, outcome.cpu_seconds)
        self.max_megabytes = max(self.max_megabytes, outcome.megabytes)
        if outcome.untyped and len(self.untyped) < 5:
            self.untyped.append(outcome.result)


class Workspace:
    """A loader's valid workspace, built once under `root`; `reset` restores the seed file's bytes."""

    def __init__(self, loader: loaders.Loader, root: Path):
        if root.exists():
            shutil.rmtree(root)
        root.mkdir(parents=True)
        self.loader, self.root = loader, root
        self.target = loader.build(root)
        self.seed = self.target.read_bytes()

    def run(self, data: bytes) -> Outcome:
        return run_one(self.loader, self.root, self.target, data)

    def warm_up(self) -> Outcome:
        """The seed through the loader once, outside any statistics (the first call imports torch,
        gguf or cryptography); it must be accepted, or the mutations start from a broken file."""
        outcome = self.run(self.seed)
        if outcome.result != "accepted":
            raise AssertionError(f"{self.loader.name}: the seed file is not accepted ({outcome.result})")
        return outcome
