"""`rtvla-edge demo`: the whole toolchain on the default student and the true-size SimLingo teacher.

    init rtvla-small, seed 0 ──export──> bundle ──validate──┐
    init simlingo,    seed 0 ──export──> bundle ────────────┴──profile──> Table 1 on this machine

Checkpoints and bundles are cached (`profiling.cache`), so only the first run pays for init and
export. Profiling gets the budget those steps leave: the student modes are cheap; the teacher's
are not (SimLingo is ~1.9 TFLOP per vision-only frame, and as shipped it re-runs the whole
sequence for every commentary token), so the demo chooses the commentary length and each teacher
mode's time budget from the time left, and prints what it chose. The teacher is always `simlingo`
at its real size: a tiny teacher would make the speedups meaningless.
"""

from __future__ import annotations

import time

from rtvla_edge.errors import ParityError
from rtvla_edge.profiling.cache import artefact_dir, cached_artefacts
from rtvla_edge.profiling.harness import ProfileOptions, run_profile

STUDENT, TEACHER, SEED = "rtvla-small", "simlingo", 0
STUDENT_ITERS, STUDENT_WARMUP = 20, 3
# Measured on a 2-core EPYC: student modes, eager baseline, machine limits twice and the teacher's
# shared warm-up take about this long; the rest of the budget is split over the three teacher modes.
PROFILE_RESERVE_S = 75.0
# Commentary length: SimLingo's commentaries are one short sentence (~10-20 tokens); fewer when the
# time left could not fit one as-shipped frame, which re-runs the sequence once per token.
LONG_TOKENS, SHORT_TOKENS, LONG_TOKENS_NEEDS_S = 16, 8, 150.0


TEACHER_PARITY_TOKENS = 8


def run_demo(budget_s: float = 300.0, progress=lambda message: None, bar=None) -> dict:
    from rtvla_edge.bundle import validate_bundle

    start = time.perf_counter()
    steps: dict[str, float] = {}
    student = cached_artefacts(STUDENT, SEED, progress=progress)
    steps.update({f"student {name}": s for name, s in student.seconds.items()})
    t0 = time.perf_counter()
    progress(f"validate {student.bundle} against {student.checkpoint}")
    validation = validate_bundle(student.bundle, student.checkpoint, samples=1, progress=progress)
    steps["student validate"] = time.perf_counter() - t0
    if not validation.report.passed:
        raise ParityError("demo: the student bundle failed validation: " + "; ".join(validation.report.failures()),
                          validation.report)
    # The true-size teacher's parity re-runs its 0.5B decoder once per compared token (the
    # KV-vs-recompute check): 32 tokens cost ~100 s here, 8 tokens a quarter of it; the demo
    # compares 8 and says so in the bundle's parity report. `rtvla-edge export` keeps 32.
    teacher = cached_artefacts(TEACHER, SEED, parity_tokens=TEACHER_PARITY_TOKENS, progress=progress)
    steps.update({f"teacher {name}": s for name, s in teacher.seconds.items()})

    left = budget_s - (time.perf_counter() - start)
    tokens = LONG_TOKENS if left >= LONG_TOKENS_NEEDS_S else SHORT_TOKENS
    teacher_budget = max(1.0, (left - PROFILE_RESERVE_S) / 3)
    spent = budget_s - left
    choices = [
        f"{left:.0f} s left for profiling after init/export/validate" if left > 0 else
        f"init/export/validate took {spent:.0f} s, over the {budget_s:.0f} s budget: profiling at its minimum "
        f"(a warm run, with everything cached, starts here)",
        f"student: {STUDENT_WARMUP} warm-up + {STUDENT_ITERS} timed runs per mode",
        f"commentary: {tokens} tokens per vision+language run (stop ids disabled)",
        f"teacher export: parity over {TEACHER_PARITY_TOKENS} greedy tokens (rtvla-edge export compares 32)",
        f"teacher: {teacher_budget:.0f} s per mode (at least one timed run each; fewer runs than "
        f"{STUDENT_ITERS} are reported as such)",
    ]
    t0 = time.perf_counter()
    report = run_profile(ProfileOptions(
        bundle=student.bundle, teacher=teacher.bundle, checkpoint=student.checkpoint, warmup=STUDENT_WARMUP,
        iters=STUDENT_ITERS, tokens=tokens, teacher_budget_s=teacher_budget,
        notes=[f"demo: {choice}" for choice in choices]), progress=progress, bar=bar)
    steps["profile"] = time.perf_counter() - t0
    report["demo"] = {
        "cold": bool(student.built or teacher.built),
        "built": {"student": list(student.built), "teacher": list(teacher.built)},
        "cache": str(artefact_dir(STUDENT, SEED).parent),
        "budget_s": budget_s,
        "wall_s": time.perf_counter() - start,
        "steps_s": steps,
        "choices": choices,
    }
    return report
