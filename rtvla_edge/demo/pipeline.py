"""`rtvla-edge demo`: the whole toolchain on the default student and the true-size SimLingo teacher.

    student lane (a child process):  init rtvla-small, seed 0 ──export──> bundle ──validate──┐
    teacher lane (this process):     init simlingo,    seed 0 ──export──> bundle ────────────┴──profile──> Table 1

The two lanes run side by side: export is mostly single-threaded (torch.export tracing, onnxscript
rewrites, onnx.checker), so on a 2-core machine the student's whole lane fits beside the
teacher's export. Profiling starts only when both lanes are done, so nothing of ours runs while it
times. Checkpoints and bundles are cached (`profiling.cache`), so only the first run pays for init
and export.

Profiling takes what it needs, not what the lanes leave of the budget: every mode's runs stop once
its median is known (`profiling.timing.StopRule`), and the teacher's slow passes (SimLingo is ~1.9
TFLOP per vision-only frame, and as shipped it re-runs the whole sequence for every commentary
token) are timed once each, their shared prefix pass once for the three modes. So a warm run (all
artefacts cached) is about as long as its profiling, and a cold one adds only the build. The
teacher is always `simlingo` at its real size: a tiny teacher would make the speedups meaningless.

Table 1's student rows are `STUDENTS`: the lane builds and validates each; the first is profiled
in full. The first student's reduced-precision bundles (`REDUCED_PRECISIONS`) are derived in the
student lane after its validation, while the teacher still exports, and timed side by side with
the fp32 bundle after the full profile (`profiling.students`, one row each).
"""

from __future__ import annotations

import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

from rtvla_edge.core.errors import ExportError, ParityError
from rtvla_edge.core.memory import release_freed_memory
from rtvla_edge.core.paths import cache_root
from rtvla_edge.exporters.cache import artefact_dir, cached_artefacts
from rtvla_edge.profiling.harness import ProfileOptions, run_profile
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.profiling.timing import StopRule
from rtvla_edge.profiling.students import student_rows, teacher_timings_of
from rtvla_edge.runtime.targets import load_target
from rtvla_edge.validate.gates import CANNOT_JUDGE


@dataclass(frozen=True)
class DemoModel:
    profile: str
    seed: int = 0


STUDENTS = (DemoModel("rtvla-small"),)
TEACHER = DemoModel("simlingo")
# Student modes: 3 warm-up runs, then runs until the median's 95% interval is within +-2% (at least
# 6, at most 20): a steady mode stops early, a noisy one runs on.
STUDENT_ITERS, STUDENT_WARMUP, STOP_WITHIN = 20, 3, 0.02
# Commentary tokens per vision+language run, cold or warm, so that their tables compare: SimLingo's
# commentaries are one short sentence (~10-20 tokens), and as shipped the teacher re-runs its whole
# sequence once per token (`rtvla-edge profile --tokens` times longer ones).
TOKENS = 8
# Seconds per teacher mode, a cap and not a target: the shared prefix pass (~5-10 s) and SimLingo as
# shipped (one pass over ~560 positions per token) get one run each, the short decoder-only parts
# of vision-only and KV-cached (~1.3 and ~1.8 s on the AVX-512 EPYC) two or three.
TEACHER_BUDGET_S = 4.0
# The true-size teacher's parity compares 8 greedy tokens (`rtvla-edge export` compares 32); the
# bundle's parity report says how many.
TEACHER_PARITY_TOKENS = 8
# The first student's reduced-precision rows. Derived as `rtvla-edge quantize` does (gated, atomic,
# its gates' samples and tokens), on a lighter diet that fits beside the teacher's export: 8
# calibration frames instead of 32, and no SmolLM2 judge (its first run exports a 0.5 GB graph);
# the manifest and the printed choices say so. Timed side by side with fp32, interleaved, until
# every row's median is known (at most REDUCED_ITERS rounds).
REDUCED_PRECISIONS = ("int8", "int4")
REDUCED_CALIBRATION_SAMPLES, REDUCED_ITERS = 8, 8


def demo_root() -> Path:
    return cache_root() / "demo"


def missing_artefacts(root: Path | None = None) -> set[str]:
    """What a run must still make: "student checkpoint", "teacher bundle", ..."""
    missing = set()
    for lane, model in [("student", s) for s in STUDENTS] + [("teacher", TEACHER)]:
        directory = artefact_dir(model.profile, model.seed, root)
        if not (directory / "ckpt.pt").is_file():
            missing.add(f"{lane} checkpoint")
        if not (directory / "bundle" / "manifest.json").is_file():
            missing.add(f"{lane} bundle")
    first = artefact_dir(STUDENTS[0].profile, STUDENTS[0].seed, root)
    missing |= {f"student {p} bundle" for p in REDUCED_PRECISIONS
                if not (reduced_bundle(first, p) / "manifest.json").is_file()}
    return missing


def run_demo(budget_s: float = 300.0, progress=lambda message: None, bar=None, plan=None) -> dict:
    """Both lanes, then profiling; the report carries the plan (`demo.costs.Estimate`) and what it cost."""
    start = time.perf_counter()
    contention = CpuContention().start()
    root = demo_root()
    missing = missing_artefacts(root)
    # spawn, not fork: the child must not inherit this process's torch and onnxruntime thread pools.
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        student_lane = pool.submit(build_students, STUDENTS, root)
        teacher = cached_artefacts(TEACHER.profile, TEACHER.seed, root=root, parity_tokens=TEACHER_PARITY_TOKENS,
                                   progress=progress)
        teacher_done = time.perf_counter() - start
        progress("teacher lane done; waiting for the student lane" if not student_lane.done() else "both lanes done")
        try:
            students = student_lane.result()
        except BrokenProcessPool:
            raise ExportError("demo: the student lane's process died before it finished (killed for memory?); "
                              "its cached artefacts are complete or absent, so a rerun resumes") from None
    steps = {f"student {name}": s for student in students for name, s in student["seconds"].items()}
    steps.update({f"teacher {name}": s for name, s in teacher.seconds.items()})
    steps_cpu = {f"student {name}": s for student in students for name, s in student["cpu_seconds"].items()}
    steps_cpu.update({f"teacher {name}": s for name, s in teacher.cpu_seconds.items()})
    lanes_s = time.perf_counter() - start

    choices = [
        f"init/export/validate took {lanes_s:.0f} s of the {budget_s:.0f} s budget; profiling takes what it needs "
        f"(each mode's runs stop once its median is known), not what is left",
        f"student: {STUDENT_WARMUP} warm-up runs per mode, then runs until the median's 95% interval is within "
        f"+-{STOP_WITHIN:.0%} (6 to {STUDENT_ITERS})",
        f"commentary: {TOKENS} tokens per vision+language run (stop ids disabled), cold or warm",
        f"teacher export: parity over {TEACHER_PARITY_TOKENS} greedy tokens (rtvla-edge export compares 32)",
        f"teacher: one shared prefix pass for its three modes, then at most {TEACHER_BUDGET_S:.0f} s per mode (at "
        f"least one timed run each; the report says how many each figure rests on)",
        f"reduced precision: {', '.join(REDUCED_PRECISIONS)} bundles derived with {REDUCED_CALIBRATION_SAMPLES} "
        f"calibration frames, gated without the SmolLM2 judge (`export --precision` runs it), timed side by side "
        f"with fp32 until every row's median is known (6 to {REDUCED_ITERS} rounds); their decoders: {CANNOT_JUDGE} "
        f"(figures reported, no pass)",
    ]
    first = students[0]
    release_freed_memory()  # the teacher's export freed ~3 GB that would otherwise stay resident through profiling
    t0, cpu = time.perf_counter(), time.process_time()
    report = run_profile(ProfileOptions(
        bundle=first["bundle"], teacher=teacher.bundle, checkpoint=first["checkpoint"], warmup=STUDENT_WARMUP,
        iters=STUDENT_ITERS, tokens=TOKENS, teacher_budget_s=TEACHER_BUDGET_S, stop_within=STOP_WITHIN,
        notes=[f"demo: {choice}" for choice in choices]), progress=progress, bar=bar)
    progress(f"time fp32, {', '.join(REDUCED_PRECISIONS)} side by side")
    report["students"] = student_rows(
        [first["bundle"], *first["reduced"].values()], load_target("cpu"), report["settings"]["threads"],
        warmup=1, iters=REDUCED_ITERS, tokens=TOKENS, teacher_timings=teacher_timings_of(report),
        stop=StopRule(STOP_WITHIN), bar=bar)
    steps["profile"], steps_cpu["profile"] = time.perf_counter() - t0, time.process_time() - cpu
    wall = time.perf_counter() - start
    report["demo"] = {
        "cold": bool(missing),
        "built": {"student": [b for s in students for b in s["built"]], "teacher": list(teacher.built)},
        "cache": str(root),
        "budget_s": budget_s,
        "wall_s": wall,
        "steps_s": steps,
        "steps_cpu_s": steps_cpu,  # CPU time of the step's process, all threads: what a busy machine does not inflate
        "lanes_s": {"teacher": teacher_done, "student": max(sum(s["seconds"].values()) for s in students),
                    "both": lanes_s},
        "choices": choices,
        "plan": plan.to_json() if plan is not None else None,
        "actual": actual_costs(wall, missing, root, contention.stop(), max(s["peak_rss_bytes"] for s in students)),
    }
    return report


def build_students(students: tuple[DemoModel, ...], root: Path) -> list[dict]:
    """The student lane (in a child process): make or reuse each student's artefacts, validate the bundle."""
    import torch

    from rtvla_edge.validate.validation import validate_bundle

    # Tracing is single-threaded anyway; the teacher lane has the other core and more arithmetic.
    torch.set_num_threads(1)
    results = []
    for student in students:
        artefacts = cached_artefacts(student.profile, student.seed, root=root, progress=_lane_progress)
        seconds, cpu_seconds = dict(artefacts.seconds), dict(artefacts.cpu_seconds)
        t0, cpu = time.perf_counter(), time.process_time()
        _lane_progress(f"validate {artefacts.bundle} against {artefacts.checkpoint}")
        validation = validate_bundle(artefacts.bundle, artefacts.checkpoint, samples=1, progress=_lane_progress)
        seconds["validate"], cpu_seconds["validate"] = time.perf_counter() - t0, time.process_time() - cpu
        if not validation.report.passed:
            raise ParityError("demo: the student bundle failed validation: " + "; ".join(validation.report.failures()))
        built, reduced = list(artefacts.built), {}
        for precision in REDUCED_PRECISIONS if student is students[0] else ():
            reduced[precision] = reduced_bundle(artefacts.bundle.parent, precision)
            if not derived_from(reduced[precision], artefacts.bundle):
                t0, cpu = time.perf_counter(), time.process_time()
                derive_reduced(artefacts, precision, reduced[precision], reduced)
                seconds[precision], cpu_seconds[precision] = time.perf_counter() - t0, time.process_time() - cpu
                built.append(f"{precision} bundle")
        results.append({"checkpoint": str(artefacts.checkpoint), "bundle": str(artefacts.bundle),
                        "reduced": {p: str(path) for p, path in reduced.items()},
                        "built": built, "seconds": seconds, "cpu_seconds": cpu_seconds,
                        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024})  # KiB on Linux
    return results


def reduced_bundle(directory: Path, precision: str) -> Path:
    """Where a student's `precision` bundle is cached, beside its fp32 bundle."""
    return directory / f"bundle-{precision}"


def derive_reduced(artefacts, precision: str, out: Path, derived: dict[str, Path]) -> None:
    """One reduced-precision bundle of the student, through the gated path `rtvla-edge quantize` takes.
    int4 reuses the int8 bundle's driving graph and resampler (both int8 in either), so the driving
    graph's calibration and sweep run once (`quantize_bundle(reuse_graphs=)`)."""
    from rtvla_edge.quantize.bundle import quantize_bundle

    earlier = [derived[p] for p in REDUCED_PRECISIONS[:REDUCED_PRECISIONS.index(precision)]]
    reuse = next((path for path in earlier if derived_from(path, artefacts.bundle)), None)
    _lane_progress(f"derive {precision} {out} from {artefacts.bundle}")
    quantize_bundle(artefacts.bundle, out, precision=precision, checkpoint=artefacts.checkpoint, force=True,
                    calibration_samples=REDUCED_CALIBRATION_SAMPLES, trained_judge=False, reuse_graphs=reuse,
                    progress=_lane_progress)


def derived_from(bundle: Path, fp32: Path) -> bool:
    """Whether `bundle` is a verified derivation of the fp32 bundle `fp32` as it is now."""
    from rtvla_edge.core.errors import BundleError
    from rtvla_edge.core.paths import sha256_file
    from rtvla_edge.runtime.manifest import MANIFEST_NAME, open_bundle

    try:
        made = open_bundle(bundle).manifest.get("derived_from") or {}
    except BundleError:
        return False
    return made.get("manifest_sha256") == sha256_file(fp32 / MANIFEST_NAME)


def _lane_progress(message: str) -> None:
    print(f"[student lane] {message}", file=sys.stderr, flush=True)


def actual_costs(wall_s: float, missing: set[str], root: Path, load: dict, student_peak: float) -> dict:
    """What the run cost, in the plan's terms: wall, disk written, peak memory per lane, machine load."""
    written = 0
    if missing:
        for lane, model in [("student", s) for s in STUDENTS] + [("teacher", TEACHER)]:
            directory = artefact_dir(model.profile, model.seed, root)
            reduced = [(f"{p} bundle", reduced_bundle(directory, p)) for p in REDUCED_PRECISIONS] if lane == "student" else []
            for kind, path in [("checkpoint", directory / "ckpt.pt"), ("bundle", directory / "bundle"), *reduced]:
                if f"{lane} {kind}" in missing:
                    written += sum(p.stat().st_size for p in ([path] if path.is_file() else path.rglob("*"))
                                   if p.is_file())
    teacher_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB
    return {"wall_s": wall_s, "disk_bytes": written, "peak_rss_teacher_lane_bytes": teacher_peak,
            "peak_rss_student_lane_bytes": student_peak, "machine_load": load}
