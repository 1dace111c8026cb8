"""The timing harness: warm-up calls that are never counted, then timed calls, raw latencies kept.

    measure(fn, warmup=3, iters=20)            fn() -> None, or {part: ms | [ms, ...]}
      warm-up:  fn() x warmup                  arena growth, kernel selection, page faults: not timed
      timed:    t0 = perf_counter(); parts = fn(); wall = perf_counter() - t0     x iters
      -> Timing(samples_ms=[wall, ...], cpu_ms=[...], parts={"prefill_ms": [...], "token_ms": [...]})

A call may report the times of its own parts (prefill, each decode step); they are kept raw too,
so a per-token statistic covers every token of every call. The process's CPU time per call (all
threads) is kept beside the wall time: on a machine shared with other work the wall time grows
with the others' load, the CPU time much less, so it tells a slow graph from a busy machine
(spinning workers count as CPU time, so it errs on the slow side). A `budget_s` stops the timed calls
early when the next one would overrun it (at least one call is always timed); the Timing then
says how many of the requested calls it measured and why, and nothing is extrapolated.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

PERCENTILES = (50, 90, 99)


@dataclass(frozen=True)
class Stats:
    """Summary of raw latencies in ms; percentiles by linear interpolation (numpy's default)."""

    count: int
    mean_ms: float
    std_ms: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float

    @classmethod
    def of(cls, samples_ms) -> "Stats":
        values = np.asarray(samples_ms, np.float64)
        if values.size == 0:
            raise ValueError("Stats.of: no samples")
        p50, p90, p99 = np.percentile(values, PERCENTILES)
        return cls(int(values.size), float(values.mean()), float(values.std()), float(p50), float(p90),
                   float(p99), float(values.max()))

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Timing:
    """One mode's measurement: raw wall times per call and per reported part."""

    samples_ms: list[float]
    warmup: int
    iterations_requested: int
    cpu_ms: list[float] = field(default_factory=list)  # process CPU time per call, all threads
    parts: dict[str, list[float]] = field(default_factory=dict)
    note: str = ""

    @property
    def stats(self) -> Stats:
        return Stats.of(self.samples_ms)

    @property
    def cpu(self) -> Stats | None:
        return Stats.of(self.cpu_ms) if self.cpu_ms else None

    @property
    def truncated(self) -> bool:
        return len(self.samples_ms) < self.iterations_requested

    def part(self, name: str) -> Stats | None:
        values = self.parts.get(name)
        return Stats.of(values) if values else None

    def to_json(self) -> dict:
        return {
            "iterations_requested": self.iterations_requested,
            "iterations": len(self.samples_ms),
            "truncated": self.truncated,
            "warmup": self.warmup,
            **self.stats.to_json(),
            "samples_ms": list(self.samples_ms),
            "cpu_ms": {**Stats.of(self.cpu_ms).to_json(), "samples_ms": list(self.cpu_ms)} if self.cpu_ms else None,
            "parts": {name: {**Stats.of(values).to_json(), "samples_ms": list(values)}
                      for name, values in self.parts.items() if values},
            "note": self.note,
        }


def measure(fn: Callable[[], dict | None], *, warmup: int, iters: int, budget_s: float | None = None,
            on_call: Callable[[int, int], None] = lambda done, total: None) -> Timing:
    """Time `iters` calls of `fn` after `warmup` untimed ones (see the module docstring)."""
    if iters < 1 or warmup < 0:
        raise ValueError(f"measure: expected iters >= 1 and warmup >= 0, found {iters} and {warmup}")
    for _ in range(warmup):
        fn()
    samples: list[float] = []
    cpu: list[float] = []
    parts: dict[str, list[float]] = {}
    started = time.perf_counter()
    while len(samples) < iters:
        t0, c0 = time.perf_counter(), time.process_time()
        reported = fn() or {}
        samples.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        for name, value in reported.items():
            parts.setdefault(name, []).extend(value if isinstance(value, (list, tuple)) else [value])
        on_call(len(samples), iters)
        spent = time.perf_counter() - started
        if budget_s is not None and len(samples) < iters and spent + spent / len(samples) > budget_s:
            break
    timing = Timing(samples, warmup, iters, cpu, parts)
    if timing.truncated:
        timing.note = (f"measured {len(samples)} of {iters} requested iterations: one takes "
                       f"{timing.stats.mean_ms / 1e3:.1f} s and this mode's budget is {budget_s:g} s; "
                       f"statistics cover the measured iterations only (nothing extrapolated)")
    return timing
