"""Parity: does the ONNX bundle compute what the checkpoint computes? (design.md section 4)

Three roles, kept apart as Polygraphy does: feeds (`rtvla_edge.core.scenes`), runners (the torch model;
the embedded runtime's sessions), and the comparator `compare`, a pure function of two arrays.
A report is data first (`to_json`), text second (`format_report`).

Pass rule per element: |c - r| <= atol OR |c - r| / |r| <= rtol. For each output the report also
gives the smallest atol (at the configured rtol) and the smallest rtol (at the configured atol)
that would have passed, so a failure says by how much.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from rtvla_edge.core.profiles import Tolerance


@dataclass
class OutputReport:
    name: str
    shape: list[int]
    max_abs: float
    mean_abs: float
    median_abs: float
    p99_abs: float
    max_rel: float
    mean_rel: float
    median_rel: float
    p99_rel: float
    min_atol_to_pass: float
    min_rtol_to_pass: float
    failing_fraction: float
    passed: bool
    max_error_m: float | None = None  # waypoint outputs: largest point-to-point distance in metres


def compare(name: str, reference: np.ndarray, candidate: np.ndarray, tol: Tolerance, metres: bool = False) -> OutputReport:
    reference = np.asarray(reference, np.float64)
    candidate = np.asarray(candidate, np.float64)
    if reference.shape != candidate.shape:
        raise ValueError(f"{name}: reference shape {reference.shape} != candidate shape {candidate.shape}")
    err = np.abs(candidate - reference)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(err == 0, 0.0, err / np.abs(reference))
    ok = (err <= tol.atol) | (rel <= tol.rtol)
    not_rel_ok, not_abs_ok = rel > tol.rtol, err > tol.atol
    flat_err, flat_rel = err.ravel(), rel.ravel()
    return OutputReport(
        name=name, shape=list(reference.shape),
        max_abs=float(flat_err.max(initial=0)), mean_abs=float(flat_err.mean()) if err.size else 0.0,
        median_abs=float(np.median(flat_err)) if err.size else 0.0,
        p99_abs=float(np.percentile(flat_err, 99)) if err.size else 0.0,
        max_rel=float(flat_rel.max(initial=0)), mean_rel=float(np.mean(flat_rel[np.isfinite(flat_rel)])) if err.size else 0.0,
        median_rel=float(np.median(flat_rel)) if err.size else 0.0,
        p99_rel=float(np.percentile(flat_rel, 99)) if err.size else 0.0,
        min_atol_to_pass=float(err[not_rel_ok].max(initial=0)),
        min_rtol_to_pass=float(rel[not_abs_ok].max(initial=0)),
        failing_fraction=float(1 - ok.mean()) if err.size else 0.0,
        passed=bool(ok.all()),
        max_error_m=float(np.linalg.norm(candidate - reference, axis=-1).max(initial=0)) if metres else None,
    )


@dataclass
class TokenReport:
    """Greedy tokens of two runners over the same inputs, compared exactly."""

    compared: int  # tokens per sample
    samples: int
    equal: bool
    first_mismatch: tuple[int, int] | None = None  # (sample, step)
    reference_head: list[int] = field(default_factory=list)  # first tokens of sample 0, for the eye
    candidate_head: list[int] = field(default_factory=list)


def agreeing_steps(a: np.ndarray, b: np.ndarray) -> int:
    """Steps before the first token mismatch: logits after it belong to different sequences."""
    mismatch = np.nonzero((a != b).any(axis=0))[0]
    return int(mismatch[0]) + 1 if mismatch.size else a.shape[1]


def compare_tokens(reference: np.ndarray, candidate: np.ndarray) -> TokenReport:
    reference, candidate = np.asarray(reference), np.asarray(candidate)
    steps = min(reference.shape[1], candidate.shape[1])
    mismatch = np.argwhere(reference[:, :steps] != candidate[:, :steps])
    equal = reference.shape == candidate.shape and mismatch.size == 0
    first = None
    if not equal:
        first = tuple(int(v) for v in mismatch[np.lexsort((mismatch[:, 0], mismatch[:, 1]))][0]) if mismatch.size else (0, steps)
    return TokenReport(compared=int(reference.shape[1]), samples=int(reference.shape[0]), equal=equal,
                       first_mismatch=first, reference_head=reference[0, :12].tolist(),
                       candidate_head=candidate[0, :12].tolist())


@dataclass
class ParityReport:
    precision: str
    tolerance: Tolerance
    samples: int
    outputs: list[OutputReport]
    checks: dict[str, TokenReport] = field(default_factory=dict)  # "greedy tokens ...": token equality
    inputs: str = "synthetic"
    tolerance_source: str = ""  # the profile whose tolerances were applied
    # Manifest fields the runtime acts on (preprocessing, camera) that differ from the checkpoint's
    # config: the graphs may agree with torch and the car still drive on other pixels.
    manifest_mismatches: list[str] = field(default_factory=list)
    # A pruned vocabulary: its size and how often the full head's unrestricted argmax fell outside
    # it along the compared trajectory (reported, not a failure: the cost of pruning).
    vocab: dict | None = None
    # Runs not made because another run is them exactly on these inputs (e.g. explain with stop ids
    # when no stop id occurs), each with why: named, so a reader sees what stands for what.
    reused: dict[str, str] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return (all(o.passed for o in self.outputs) and all(c.equal for c in self.checks.values())
                and not self.manifest_mismatches)

    def failures(self) -> list[str]:
        out = [f"{o.name}: max abs {o.max_abs:.3g} (atol {self.tolerance.atol:g}), max rel {o.max_rel:.3g} "
               f"(rtol {self.tolerance.rtol:g}); {o.failing_fraction:.2%} of elements fail; would pass at "
               f"atol {o.min_atol_to_pass:.3g}" for o in self.outputs if not o.passed]
        out += [f"{name}: first mismatch at sample {c.first_mismatch[0]}, step {c.first_mismatch[1]}"
                for name, c in self.checks.items() if not c.equal]
        return out + self.manifest_mismatches

    def to_json(self) -> dict:
        return {
            "passed": self.passed, "precision": self.precision, "tolerance": asdict(self.tolerance),
            "samples": self.samples, "inputs": self.inputs, "tolerance_source": self.tolerance_source,
            "outputs": [asdict(o) for o in self.outputs],
            "checks": {k: asdict(v) for k, v in self.checks.items()},
            "manifest_mismatches": list(self.manifest_mismatches),
            "vocab": self.vocab,
            "reused": dict(self.reused),
            "failures": self.failures(),
        }

    def summary(self) -> dict:
        """The manifest's parity summary: verdict and worst error per output."""
        return {
            "passed": self.passed, "precision": self.precision, "tolerance": asdict(self.tolerance),
            "samples": self.samples,
            "max_abs": {o.name: o.max_abs for o in self.outputs},
            "max_error_m": {o.name: o.max_error_m for o in self.outputs if o.max_error_m is not None},
            "checks": {k: v.equal for k, v in self.checks.items()},
            **({"vocab": {k: v for k, v in self.vocab["unrestricted_argmax"].items() if k != "first"}}
               if self.vocab else {}),
        }


def format_report(report: ParityReport) -> str:
    head = (f"parity ({report.precision}, atol {report.tolerance.atol:g}, rtol {report.tolerance.rtol:g}, "
            f"{report.samples} {report.inputs} samples)")
    rows = [("output", "shape", "max abs", "p99 abs", "max rel", "min atol", "metres", "")]
    for o in report.outputs:
        rows.append((o.name, "x".join(map(str, o.shape)), f"{o.max_abs:.2e}", f"{o.p99_abs:.2e}", f"{o.max_rel:.2e}",
                     f"{o.min_atol_to_pass:.2e}", "" if o.max_error_m is None else f"{o.max_error_m:.2e}",
                     "ok" if o.passed else "FAIL"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [head] + ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    for name, check in report.checks.items():
        verdict = "ok" if check.equal else f"FAIL at sample {check.first_mismatch[0]}, step {check.first_mismatch[1]}"
        lines.append(f"{name}: {check.samples} x {check.compared} tokens {verdict}")
    lines += [f"{name}: {why}" for name, why in report.reused.items()]
    if report.vocab:
        out = report.vocab["unrestricted_argmax"]
        lines.append(f"vocabulary ({report.vocab['size']} ids): the full head's unrestricted argmax fell outside it "
                     f"at {out['outside']} of {out['steps']} steps ({out['share']:.1%})")
    lines.append("PASS" if report.passed else "FAIL: " + "; ".join(report.failures()))
    return "\n".join(lines)
