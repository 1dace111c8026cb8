"""Task-level gates for reduced precision: the field's metrics as pure functions of arrays, and verdicts.

A quantized bundle is not held to fp32's element tolerances (no int8 graph passes atol 1e-4);
it is held to what the task needs, against the same model at fp32:

    driving:   waypoint error per point (max and p99 over every waypoint of every sample), in
               metres and relative to the sample's own path extent (its farthest fp32 waypoint,
               at least EXTENT_FLOOR_M), path and speed waypoints alike; the visual tokens' cosine
    resampler: the latents' cosine
    language:  teacher-forced over every position of held-out text (no margin filter), as
               llama.cpp's `perplexity --kl-divergence` reports a quantized model: the perplexity
               ratio (candidate over fp32), the mean and 99th percentile of KL(fp32 || candidate)
               per position, and the share of positions with the same top-1; beside them greedy
               agreement, the matching prefix of the first N generated tokens

Limits live in the model profiles ([gates.<precision>]); a metric with no limit is reported, not
gated. A check is judged on a model: the bundle's own, or a trained judge of the recipe. A model
that cannot be judged (untrained weights: tiny logit margins make any rounding flip its tokens)
gets its figures reported and `passed: None`, never a pass. A check whose figure could not be
measured fails: no evidence is not a pass.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rtvla_edge.core.profiles import METRICS

EXTENT_FLOOR_M = 1.0  # below a 1 m plan (a stopped car) relative error is judged against 1 m
BUNDLE = "bundle"  # `judged_on` of a check measured on the bundle's own graph
CANNOT_JUDGE = "untrained weights: the language gate cannot judge this model"


def waypoint_errors(reference: np.ndarray, candidate: np.ndarray) -> dict[str, float]:
    """(B, N, 2) metres -> the point-to-point distance over all B x N points: max and p99 in metres,
    and the same relative to each sample's extent (farthest reference point, >= EXTENT_FLOOR_M)."""
    reference, candidate = np.asarray(reference, np.float64), np.asarray(candidate, np.float64)
    distance = np.linalg.norm(candidate - reference, axis=-1)  # (B, N)
    reach = np.linalg.norm(reference, axis=-1).max(axis=-1, keepdims=True)  # (B, 1)
    relative = distance / np.maximum(reach, EXTENT_FLOOR_M)
    return {"max_m": float(distance.max()), "p99_m": float(np.percentile(distance, 99)),
            "max_rel": float(relative.max()), "p99_rel": float(np.percentile(relative, 99)),
            "extent_m": float(reach.max())}


def driving_figures(expected: dict, found: dict) -> dict:
    """The driving gate's figures from each side's path, speed_waypoints and visual_tokens (batched)."""
    figures = {}
    for output, prefix in (("path", "path"), ("speed_waypoints", "speed")):
        errors = waypoint_errors(expected[output], found[output])
        figures.update({f"{prefix}_{k}": v for k, v in errors.items()})
    cosine = token_cosine(expected["visual_tokens"], found["visual_tokens"])
    return {**figures, "visual_cosine_min": cosine["min"], "visual_cosine_mean": cosine["mean"]}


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
    differing step. A small one is a near tie, where any rounding may flip the token (and all
    after it): a greedy prefix measures where the first tie fell, which is why it is reported."""
    reference, candidate = np.asarray(reference), np.asarray(candidate)
    steps = reference.shape[1]
    differs = reference != candidate[:, :steps]
    margins = []
    for row in np.flatnonzero(differs.any(axis=1)):
        top = np.sort(np.asarray(reference_logits[row, differs[row].argmax()], np.float64))[-2:]
        margins.append(round(float(top[1] - top[0]), 4))
    return margins


def _log_softmax(logits: np.ndarray) -> np.ndarray:
    shifted = logits - logits.max(axis=-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(axis=-1, keepdims=True))


class NextTokenFigures:
    """Teacher-forced next-token statistics of a candidate against a reference, position by position.

    `add` takes the two models' logits at the same positions of the same sequence and the tokens
    that follow them; rows are reduced as they come, so a long text over a 151,655-id vocabulary
    never holds more than the rows of one call.
    """

    def __init__(self):
        self._nll_reference, self._nll_candidate, self._kl, self._same = [], [], [], []

    def add(self, reference_logits: np.ndarray, candidate_logits: np.ndarray, targets: np.ndarray) -> None:
        """(n, V) logits each and (n,) next-token positions in those V columns."""
        p = _log_softmax(np.asarray(reference_logits, np.float64).reshape(-1, np.shape(reference_logits)[-1]))
        q = _log_softmax(np.asarray(candidate_logits, np.float64).reshape(-1, np.shape(candidate_logits)[-1]))
        rows, targets = np.arange(len(p)), np.asarray(targets).reshape(-1)
        self._nll_reference.append(-p[rows, targets])
        self._nll_candidate.append(-q[rows, targets])
        self._kl.append(np.maximum((np.exp(p) * (p - q)).sum(axis=-1), 0.0))  # >= 0 up to rounding
        self._same.append(p.argmax(axis=-1) == q.argmax(axis=-1))

    def figures(self) -> dict:
        """ppl_ratio, kl_mean, kl_p99, same_top1 over every position added, and the reference's ppl."""
        if not self._kl:
            return {"positions": 0}
        nll_p, nll_q = np.concatenate(self._nll_reference), np.concatenate(self._nll_candidate)
        kl = np.concatenate(self._kl)
        return {"ppl_ratio": float(np.exp(nll_q.mean() - nll_p.mean())), "kl_mean": float(kl.mean()),
                "kl_p99": float(np.percentile(kl, 99)), "same_top1": float(np.concatenate(self._same).mean()),
                "positions": int(kl.size), "reference_ppl": float(np.exp(nll_p.mean()))}


@dataclass
class GateCheck:
    graph: str
    metric: str
    value: float | None
    limit: float
    side: str  # "max": value <= limit passes; "min": value >= limit passes
    judged_on: str = BUNDLE  # the model the figure was measured on: the bundle's, or a trained judge
    judgeable: bool = True  # False: this model cannot be judged on this metric (untrained weights)

    @property
    def passed(self) -> bool | None:
        if not self.judgeable:
            return None  # reported, never a pass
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
        where = f"{self.graph}" if self.judged_on == BUNDLE else f"{self.graph} ({self.judged_on})"
        op = "<=" if self.side == "max" else ">="
        if self.value is None:
            return f"{where}: {self.metric} could not be measured, needs {op} {self.limit:g}"
        verdict = ("cannot judge" if self.passed is None else
                   f"{'passes' if self.passed else 'fails'} by {abs(self.margin):.3g}")
        return f"{where}: {self.metric} = {self.value:.4g}, needs {op} {self.limit:g} ({verdict})"

    def to_json(self) -> dict:
        return {"graph": self.graph, "metric": self.metric, "value": self.value, "limit": self.limit,
                "passed": self.passed, "judged_on": self.judged_on, "side": self.side, "margin": self.margin}


@dataclass
class GateReport:
    precision: str
    samples: int
    checks: list[GateCheck]
    figures: dict = field(default_factory=dict)  # graph -> every measured figure, gated or not
    tolerance_source: str = ""
    notes: list[str] = field(default_factory=list)  # e.g. a judge that was not run, and why
    proven: dict[str, str] = field(default_factory=dict)  # graph -> how it was proven without checks here

    @property
    def failed(self) -> bool:
        """Any check failed: the bundle is not shipped."""
        return any(c.passed is False for c in self.checks)

    @property
    def passed(self) -> bool | None:
        """True when every check passed, False when one failed, None when nothing failed but some
        check could not judge its model (the bundle ships, and says it was not judged)."""
        if self.failed:
            return False
        return None if any(c.passed is None for c in self.checks) else True

    def failures(self) -> list[str]:
        return [c.describe() for c in self.checks if c.passed is False]

    def graph_passed(self, graph: str) -> bool | None:
        """One graph's verdict, as `passed` is the bundle's; None also when no check judged it."""
        verdicts = [c.passed for c in self.checks if c.graph == graph]
        if False in verdicts:
            return False
        if not verdicts:
            return True if graph in self.proven else None
        return None if None in verdicts else True

    def graph_gate(self, graph: str) -> dict:
        """What the manifest records for one graph: its checks and verdict."""
        return {"precision": self.precision, "passed": self.graph_passed(graph),
                "checks": [c.to_json() for c in self.checks if c.graph == graph],
                **({"proven": self.proven[graph]} if graph in self.proven else {}),
                "tolerance_source": self.tolerance_source}

    def to_json(self) -> dict:
        return {"passed": self.passed, "precision": self.precision, "samples": self.samples,
                "tolerance_source": self.tolerance_source, "checks": [c.to_json() for c in self.checks],
                "proven": self.proven, "figures": self.figures, "notes": self.notes, "failures": self.failures()}


def judge(precision: str, samples: int, figures: dict, limits: dict, source: str = "", notes=(), *,
          judged_on: str = BUNDLE, judgeable=lambda graph, metric: True) -> GateReport:
    """Checks for every limit whose metric was measured; `figures` maps graph -> {metric: value}.
    judgeable(graph, metric): False where the model cannot be judged (its figure is still reported)."""
    checks = []
    for metric, limit in limits.items():
        graph, side = METRICS[metric]
        if graph in figures and metric in figures[graph]:
            checks.append(GateCheck(graph, metric, figures[graph][metric], float(limit), side, judged_on,
                                    judgeable(graph, metric)))
    return GateReport(precision, samples, checks, figures, source, list(notes))


def format_gates(report: GateReport) -> str:
    lines = [f"gates ({report.precision}, {report.samples} samples, limits from {report.tolerance_source or '?'})"]
    for c in report.checks:
        mark = {True: "ok  ", False: "FAIL", None: "n/j "}[c.passed]
        lines.append(f"  {mark} {c.describe()}")
    gated = {(c.graph, c.metric) for c in report.checks if c.judged_on == BUNDLE}
    for graph, values in report.figures.items():
        shown = {k: v for k, v in values.items() if (graph, k) not in gated and isinstance(v, (int, float, str))}
        if shown:
            lines.append(f"  (reported) {graph}: " + ", ".join(
                f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in shown.items()))
        for key in (k for k in values if k.endswith("divergence_margins") and values[k]):
            lines.append(f"  (reported) {graph}: {key.replace('_', ' ')} (fp32 top-1 minus top-2 where the "
                         f"greedy tokens first differ) {values[key]}")
    lines += [f"  note: {n}" for n in report.notes]
    verdict = {True: "PASS", None: "NOT JUDGED (nothing failed; see n/j above)"}
    lines.append(verdict[report.passed] if report.passed is not False else "FAIL: " + "; ".join(report.failures()))
    return "\n".join(lines)
