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

A `StopRule` ends the timed calls once the figure is known: when the median's 95% confidence
interval (distribution-free, from order statistics) lies within a stated fraction of the median.
`iters` is then the most calls a mode may take, and the Timing says how many it took and why: a
steady mode stops after a few calls, a noisy one runs on, and no fixed count is guessed per mode.
"""

from __future__ import annotations

import math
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


def median_interval(samples_ms, confidence: float = 0.95) -> tuple[float, float] | None:
    """A distribution-free `confidence` interval for the median: the order statistics x_(j) and
    x_(n+1-j), with j the largest rank for which P(Binomial(n, 1/2) < j) <= (1 - confidence) / 2.
    None while n is too small for any pair of order statistics to cover it (n < 6 at 95%)."""
    values = sorted(samples_ms)
    n, tail = len(values), (1 - confidence) / 2
    below, j = 0.0, 0
    while j < n // 2:
        below += math.comb(n, j) / 2 ** n  # P(Binomial(n, 1/2) = j): now P(... < j + 1)
        if below > tail:
            break
        j += 1
    return (values[j - 1], values[n - j]) if j else None


def median_half_width(samples_ms) -> float | None:
    """`median_interval`'s larger side as a fraction of the median, or None (too few samples)."""
    interval = median_interval(samples_ms)
    if interval is None:
        return None
    median = float(np.median(samples_ms))
    return max(median - interval[0], interval[1] - median) / median


@dataclass(frozen=True)
class StopRule:
    """Stop timing once the median's 95% interval lies within +-`within` of the median (after at
    least `min_iters` calls)."""

    within: float = 0.02
    min_iters: int = 6

    def met(self, samples_ms) -> bool:
        width = median_half_width(samples_ms) if len(samples_ms) >= self.min_iters else None
        return width is not None and width <= self.within

    def to_json(self) -> dict:
        return {"median_ci": 0.95, "within": self.within, "min_iters": self.min_iters}


@dataclass
class Timing:
    """One mode's measurement: raw wall times per call and per reported part."""

    samples_ms: list[float]
    warmup: int
    iterations_requested: int
    cpu_ms: list[float] = field(default_factory=list)  # process CPU time per call, all threads
    parts: dict[str, list[float]] = field(default_factory=dict)
    note: str = ""
    stop_rule: StopRule | None = None  # when given: `iterations_requested` is the most calls it could take
    stopped_by_rule: bool = False  # the rule was met before the most calls

    @property
    def stats(self) -> Stats:
        return Stats.of(self.samples_ms)

    @property
    def cpu(self) -> Stats | None:
        return Stats.of(self.cpu_ms) if self.cpu_ms else None

    @property
    def truncated(self) -> bool:
        """Fewer calls than asked for, for want of time (not because the stop rule was met)."""
        return len(self.samples_ms) < self.iterations_requested and not self.stopped_by_rule

    @property
    def median_half_width(self) -> float | None:
        """The median's 95% interval's larger side as a fraction of it (None below 6 calls)."""
        return median_half_width(self.samples_ms)

    def part(self, name: str) -> Stats | None:
        values = self.parts.get(name)
        return Stats.of(values) if values else None

    def to_json(self) -> dict:
        return {
            "iterations_requested": self.iterations_requested,
            "iterations": len(self.samples_ms),
            "truncated": self.truncated,
            "stop_rule": self.stop_rule.to_json() if self.stop_rule else None,
            "stopped_by_rule": self.stopped_by_rule,
            "median_ci95_ms": median_interval(self.samples_ms),
            "median_ci95_half_width": self.median_half_width,
            "warmup": self.warmup,
            **self.stats.to_json(),
            "samples_ms": list(self.samples_ms),
            "cpu_ms": {**Stats.of(self.cpu_ms).to_json(), "samples_ms": list(self.cpu_ms)} if self.cpu_ms else None,
            "parts": {name: {**Stats.of(values).to_json(), "samples_ms": list(values)}
                      for name, values in self.parts.items() if values},
            "note": self.note,
        }


def measure(fn: Callable[[], dict | None], *, warmup: int, iters: int, budget_s: float | None = None,
            stop: StopRule | None = None, on_call: Callable[[int, int], None] = lambda done, total: None) -> Timing:
    """Time up to `iters` calls of `fn` after `warmup` untimed ones (see the module docstring)."""
    if iters < 1 or warmup < 0:
        raise ValueError(f"measure: expected iters >= 1 and warmup >= 0, found {iters} and {warmup}")
    for _ in range(warmup):
        fn()
    samples: list[float] = []
    cpu: list[float] = []
    parts: dict[str, list[float]] = {}
    started, stopped = time.perf_counter(), False
    while len(samples) < iters:
        t0, c0 = time.perf_counter(), time.process_time()
        reported = fn() or {}
        samples.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        for name, value in reported.items():
            parts.setdefault(name, []).extend(value if isinstance(value, (list, tuple)) else [value])
        on_call(len(samples), iters)
        if stop is not None and len(samples) < iters and stop.met(samples):
            stopped = True
            break
        spent = time.perf_counter() - started
        if budget_s is not None and len(samples) < iters and spent + spent / len(samples) > budget_s:
            break
    timing = Timing(samples, warmup, iters, cpu, parts, stop_rule=stop, stopped_by_rule=stopped)
    if timing.stopped_by_rule:
        timing.note = stopped_note(timing)
    elif timing.truncated:
        timing.note = (f"measured {len(samples)} of {iters} requested iterations: one takes "
                       f"{timing.stats.mean_ms / 1e3:.1f} s and this mode's budget is {budget_s:g} s; "
                       f"statistics cover the measured iterations only (nothing extrapolated)")
    return timing


def stopped_note(timing: Timing) -> str:
    low, high = median_interval(timing.samples_ms)
    return (f"stopped after {len(timing.samples_ms)} of at most {timing.iterations_requested} runs: the median's 95% "
            f"interval [{low:,.1f}, {high:,.1f}] ms is within +-{timing.median_half_width:.1%} of it "
            f"(the rule: +-{timing.stop_rule.within:.0%})")
