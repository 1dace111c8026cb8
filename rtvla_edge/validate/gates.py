"""Task-level parity gates for reduced precision: pure functions of arrays, and their verdicts.

A quantized bundle is not held to fp32's element tolerances (no int8 graph passes atol 1e-4);
it is held to what the task needs, against the fp32 checkpoint:

    driving:   waypoint error in metres (max and p99 over every waypoint of every sample), path
               and speed waypoints alike; cosine of the visual tokens the language branch reads
    language:  greedy-token agreement over N tokens (the matching prefix, per sample: after the
               first flip the two runs decode different sequences), and teacher-forced top-1
               agreement, counted only where the fp32 top-1/top-2 logit margin is clear (a
               near-tie flips under any rounding and says nothing about the recipe)

Limits live in the model profiles ([gates.<precision>]); a metric with no limit is reported,
not gated. A failing check names the graph, the metric and the margin by which it failed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from rtvla_edge.core.profiles import METRICS, SETTINGS

def waypoint_errors(reference: np.ndarray, candidate: np.ndarray) -> dict[str, float]:
    """(B, N, 2) metres -> max and p99 of the point-to-point distance over all B x N points."""
    distance = np.linalg.norm(np.asarray(candidate, np.float64) - np.asarray(reference, np.float64), axis=-1)
    return {"max_m": float(distance.max()), "p99_m": float(np.percentile(distance, 99))}


def token_cosine(reference: np.ndarray, candidate: np.ndarray) -> dict[str, float]:
    """(B, T, D) -> min and mean over tokens of the cosine between reference and candidate rows."""
    a, b = np.asarray(reference, np.float64), np.asarray(candidate, np.float64)
    norms = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    cosine = (a * b).sum(-1) / np.maximum(norms, 1e-30)
    return {"min": float(cosine.min()), "mean": float(cosine.mean())}


def greedy_agreement(reference: np.ndarray, candidate: np.ndarray) -> float:
    """Mean over samples of the fraction of steps before the first differing token."""
    reference, candidate = np.asarray(reference), np.asarray(candidate)
    steps = reference.shape[1]
    differs = reference != candidate[:, :steps]
    prefix = np.where(differs.any(axis=1), differs.argmax(axis=1), steps)
    return float(prefix.mean() / steps) if steps else 1.0


def divergence_margins(reference: np.ndarray, reference_logits: np.ndarray, candidate: np.ndarray) -> list[float]:
    """Per sample whose greedy tokens differ: the reference's top-1 minus top-2 logit at the first
    differing step. Below the clear margin it was a near tie, where any rounding may flip the token
    (and everything after it: a greedy prefix measures where the first tie fell, not the recipe)."""
    reference, candidate = np.asarray(reference), np.asarray(candidate)
    steps = reference.shape[1]
    differs = reference != candidate[:, :steps]
    margins = []
    for row in np.flatnonzero(differs.any(axis=1)):
        top = np.sort(np.asarray(reference_logits[row, differs[row].argmax()], np.float64))[-2:]
        margins.append(round(float(top[1] - top[0]), 4))
    return margins


def forced_agreement(reference_logits: np.ndarray, candidate_logits: np.ndarray, clear_margin: float) -> dict:
    """Top-1 agreement at the positions where the reference's top-1 leads its top-2 by >= clear_margin.

    Both logits are (B, T, V) from the same teacher-forced sequence. `counted` says how many
    positions the figure rests on; with none counted the agreement is None (no evidence).
    """
    ref = np.asarray(reference_logits, np.float64)
    top2 = np.partition(ref, -2, axis=-1)[..., -2:]
    margin = top2[..., 1] - top2[..., 0]
    clear = margin >= clear_margin
    same = ref.argmax(-1) == np.asarray(candidate_logits).argmax(-1)
    counted = int(clear.sum())
    return {"agreement": float(same[clear].mean()) if counted else None, "counted": counted,
            "positions": int(clear.size), "all_positions_agreement": float(same.mean()),
            "median_margin": float(np.median(margin))}


@dataclass
class GateCheck:
    graph: str
    metric: str
    value: float | None
    limit: float
    side: str  # "max": value <= limit passes; "min": value >= limit passes

    @property
    def passed(self) -> bool:
        if self.value is None:
            return False  # no evidence is not a pass
        return self.value <= self.limit if self.side == "max" else self.value >= self.limit

    @property
    def margin(self) -> float | None:
        """How far inside (+) or outside (-) the limit the value lies."""
        if self.value is None:
            return None
        return self.limit - self.value if self.side == "max" else self.value - self.limit

    def describe(self) -> str:
        if self.value is None:
            return f"{self.graph}: {self.metric} could not be measured (no counted positions), limit {self.limit:g}"
        op = "<=" if self.side == "max" else ">="
        return (f"{self.graph}: {self.metric} = {self.value:.4g}, needs {op} {self.limit:g} "
                f"({'passes' if self.passed else 'fails'} by {abs(self.margin):.3g})")


@dataclass
class GateReport:
    precision: str
    samples: int
    checks: list[GateCheck]
    figures: dict = field(default_factory=dict)  # graph -> every measured figure, gated or not
    tolerance_source: str = ""
    notes: list[str] = field(default_factory=list)  # e.g. a judge that was not run, and why

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def failures(self) -> list[str]:
        return [c.describe() for c in self.checks if not c.passed]

    def graph_gate(self, graph: str) -> dict:
        """What the manifest records for one graph: its checks and verdict."""
        checks = [c for c in self.checks if c.graph == graph]
        return {"precision": self.precision, "passed": all(c.passed for c in checks),
                "checks": {c.metric: {"value": c.value, "limit": c.limit, "side": c.side} for c in checks},
                "tolerance_source": self.tolerance_source}

    def to_json(self) -> dict:
        return {"passed": self.passed, "precision": self.precision, "samples": self.samples,
                "tolerance_source": self.tolerance_source,
                "checks": [{**asdict(c), "passed": c.passed, "margin": c.margin} for c in self.checks],
                "figures": self.figures, "notes": self.notes, "failures": self.failures()}


def judge(precision: str, samples: int, figures: dict, limits: dict, source: str = "", notes=()) -> GateReport:
    """Checks for every limit whose metric was measured; `figures` maps graph -> {metric: value}."""
    checks = []
    for metric, limit in limits.items():
        if metric in SETTINGS:
            continue
        graph, side = METRICS[metric]
        if graph in figures and metric in figures[graph]:
            checks.append(GateCheck(graph, metric, figures[graph][metric], float(limit), side))
    return GateReport(precision, samples, checks, figures, source, list(notes))


def format_gates(report: GateReport) -> str:
    lines = [f"gates ({report.precision}, {report.samples} samples, limits from {report.tolerance_source or '?'})"]
    gated = {(c.graph, c.metric) for c in report.checks}
    for c in report.checks:
        lines.append(f"  {'ok  ' if c.passed else 'FAIL'} {c.describe()}")
    for graph, values in report.figures.items():
        shown = {k: v for k, v in values.items() if (graph, k) not in gated and not isinstance(v, (dict, list))}
        if shown:
            lines.append(f"  (reported) {graph}: " + ", ".join(
                f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in shown.items()))
        for key in (k for k in values if k.endswith("divergence_margins") and values[k]):
            lines.append(f"  (reported) {graph}: {key.replace('_', ' ')} (fp32 top-1 minus top-2 where the "
                         f"greedy tokens first differ) {values[key]}")
    lines += [f"  note: {n}" for n in report.notes]
    lines.append("PASS" if report.passed else "FAIL: " + "; ".join(report.failures()))
    return "\n".join(lines)
