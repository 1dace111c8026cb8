"""`rtvla-edge profile`: every mode of the student and the teacher, measured in one run.

Order, and why:
1. Open every runner first: a provider that is missing fails in a second, not after minutes.
2. Machine limits (GEMM, bandwidth), then the student modes, the eager baseline, the teacher
   modes, then the limits again: a machine that changed speed during the run shows as two
   different limits, and fractions use the higher (the stricter).
3. Teacher modes share one warm-up (their graphs are the same sessions), and each has a time
   budget: SimLingo as shipped re-runs the whole sequence per token, tens of seconds a frame on a
   CPU; a mode that would overrun measures fewer iterations and says so. By default the modes also
   share one timed prefix pass (InternViT, ~95% of a vision-only frame, the same graph on the same
   frame in every mode): a mode's frame is that pass's median plus its own passes, timed after it
   (`teacher_frames="whole"` times every frame whole; benchmarks/teacher_frames.py runs both
   in one run and compares the ratios).
4. With a `stop_within`, a mode stops once its median's 95% interval is that close (timing.StopRule):
   the student's steady modes take a few runs, a noisy one takes more, up to `iters`.
5. Traces come last, from fresh sessions with the profiler on, so profiler overhead never enters
   the timed numbers.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from rtvla_edge.core.errors import ProviderError
from rtvla_edge.core.memory import release_freed_memory
from rtvla_edge.profiling import efficiency
from rtvla_edge.profiling.eager import EagerDriving, unavailable_reason
from rtvla_edge.profiling.machine import measure_limits
from rtvla_edge.profiling.modes import StudentModes, TeacherModes
from rtvla_edge.profiling.report import build_report
from rtvla_edge.profiling.stamp import CpuContention, bundle_identity, machine
from rtvla_edge.profiling.timing import StopRule, Timing, measure
from rtvla_edge.profiling.trace import summarize_trace
from rtvla_edge.runtime.session import physical_cores
from rtvla_edge.runtime.targets import load_target

DESCRIPTIONS = {
    "student_vision": "DrivingRunner.step per frame (preprocessing + driving graph)",
    "student_vision_language": "driving step + resampler + KV-cached commentary of N tokens",
    "student_eager": "PyTorch eager forward of the same checkpoint's driving branch (graph input, no preprocessing)",
    "teacher_vision": "preprocessing + prefix (InternViT, projector) + decoder over prompt and queries + heads",
    "teacher_kv": "prefix + KV-cached commentary of N tokens + waypoint pass",
    "teacher_shipped": "prefix + commentary of N tokens re-running the whole sequence per token (SimLingo as shipped) + waypoint pass",
}


SHARED_WARMUP = "warm-up: the teacher's shared one (its graphs are the same sessions in every mode)."


@dataclass
class ProfileOptions:
    bundle: str | Path
    teacher: str | Path | None = None
    checkpoint: str | Path | None = None
    provider: str = "cpu"  # a target name or a target .toml
    warmup: int = 3
    iters: int = 20
    tokens: int = 32
    threads: int | None = None
    teacher_budget_s: float = 120.0  # per teacher mode, warm-up excluded
    teacher_frames: str = "shared-prefix"  # or "whole": see the module docstring, step 3
    stop_within: float | None = None  # a mode's runs end once its median's 95% interval is within this fraction
    trace_dir: str | Path | None = None
    notes: list[str] = field(default_factory=list)  # the caller's (e.g. the demo's choices)


def run_profile(options: ProfileOptions, progress=lambda message: None, bar=None) -> dict:
    """Measure every mode; returns the report (a JSON-ready dict, see `report.build_report`)."""
    target = load_target(options.provider)
    if options.trace_dir and "openvino" in target.providers:
        raise ProviderError(f"--trace writes onnxruntime's profiler traces; target {target.name} runs graphs on "
                            f"OpenVINO, which has no such trace here: profile without --trace")
    threads = options.threads or target.threads or physical_cores()
    bar = bar or (lambda label: (lambda done, total: None))
    if options.teacher_frames not in TEACHER_FRAMES:
        raise ValueError(f"teacher_frames: expected one of {list(TEACHER_FRAMES)}, found {options.teacher_frames!r}")
    stop = None if options.stop_within is None else StopRule(options.stop_within)
    progress(f"open {options.bundle} on {target.name} ({threads} threads)")
    student = StudentModes(options.bundle, target, threads)
    teacher = None
    if options.teacher is not None:
        progress(f"open teacher {options.teacher}")
        teacher = TeacherModes(options.teacher, target, threads)

    contention = CpuContention().start()
    progress("measure machine limits (GEMM, bandwidth)")
    limits = [measure_limits(threads)]
    timings = {
        "student_vision": measure(student.vision(), warmup=options.warmup, iters=options.iters, stop=stop,
                                  on_call=bar("student vision-only")),
        "student_vision_language": measure(student.vision_language(options.tokens), warmup=options.warmup,
                                           iters=options.iters, stop=stop, on_call=bar("student vision+language")),
    }
    eager_reason, eager = unavailable_reason(options.checkpoint), None
    if eager_reason is None:
        progress(f"PyTorch eager baseline from {options.checkpoint}")
        eager = EagerDriving(options.checkpoint, student.bundle, student.scene, threads)
        timings["student_eager"] = measure(eager.run(), warmup=options.warmup, iters=options.iters, stop=stop,
                                           on_call=bar("student PyTorch eager"))
        del eager.model  # the teacher's weights need the memory more
    if teacher is not None:
        timings.update(measure_teacher(teacher, options, stop, bar, progress))
        teacher.close()  # before the limits' buffers: the run's peak memory is then the teacher's modes
        release_freed_memory()
    progress("measure machine limits again")
    limits.append(measure_limits(threads))
    load = contention.stop()
    trace = trace_graphs(options, target, threads, teacher is not None, progress) if options.trace_dir else None

    runners = student.status + (teacher.status if teacher else ())
    stamp = machine(threads)
    stamp.update({
        "target": target.to_json(),
        "providers_requested": list(student.status[0].requested),
        "providers_in_use": sorted({p for s in runners for p in s.in_use}),
        "downgrades": [s.reason for s in runners if s.downgraded],
        # per graph, what actually ran it: backend, device, the precision it compiled for, providers
        "graph_sessions": {"student": [s.to_json() for s in student.status],
                           "teacher": [s.to_json() for s in teacher.status] if teacher else []},
        "precision": {"bundle": student.bundle.manifest.get("precision"), "execution": target.precision},
        "student_bundle": bundle_identity(student.bundle),
        "teacher_bundle": bundle_identity(teacher.bundle) if teacher else None,
        "machine_load": load,
    })
    graphs = graph_costs(student, teacher)
    stricter = max(limits, key=lambda lim: lim.gemm_gflops_peak)
    return build_report(
        settings={"provider": target.name, "warmup": options.warmup, "iters": options.iters, "tokens": options.tokens,
                  "threads": threads, "teacher_budget_s": options.teacher_budget_s if teacher else None,
                  "statistic": "p50_ms", "stop_ids": "disabled: every V+L run decodes exactly `tokens` tokens",
                  "stop_rule": stop.to_json() if stop else None, "teacher_frames": options.teacher_frames if teacher else None,
                  "teacher_warmup": "1 shared run (explain, KV-cached, 2 tokens) before the teacher modes" if teacher else None},
        stamp=stamp, limits=limits, timings=timings, descriptions=DESCRIPTIONS,
        efficiency=efficiency.of_modes(timings, graphs, stricter, spinning=target.spin), graphs=graphs,
        eager={"available": eager is not None, "reason": eager_reason,
               "checkpoint_matches_bundle": eager.matches_bundle if eager else None},
        student_profile=student.bundle.manifest["model"].get("profile"),
        teacher_profile=teacher.bundle.manifest["model"].get("profile") if teacher else None,
        notes=run_notes(options, target, eager_reason, eager, load), trace=trace,
    )


TEACHER_FRAMES = ("shared-prefix", "whole")


def measure_teacher(teacher: TeacherModes, options: ProfileOptions, stop: StopRule | None, bar,
                    progress) -> dict[str, Timing]:
    """The three teacher modes after one shared warm-up, each within the teacher's time budget;
    their frames timed whole, or as one shared prefix pass plus each mode's own passes."""
    progress("teacher warm-up: one KV-cached explain of 2 tokens")
    teacher.warm_up()
    prefix = None
    if options.teacher_frames == "whole":
        calls = (teacher.vision(), teacher.vision_language(options.tokens, use_cache=True),
                 teacher.vision_language(options.tokens, use_cache=False))
    else:
        prefix = measure(teacher.prefix(), warmup=0, iters=options.iters, budget_s=options.teacher_budget_s,
                         stop=stop, on_call=bar("teacher prefix (shared)"))
        calls = (teacher.vision_after_prefix(), teacher.vision_language_after_prefix(options.tokens, use_cache=True),
                 teacher.vision_language_after_prefix(options.tokens, use_cache=False))
    timings = {}
    for (name, label), fn in zip((("teacher_vision", "teacher vision-only"), ("teacher_kv", "teacher KV-cached V+L"),
                                  ("teacher_shipped", "teacher as shipped V+L")), calls):
        timing = measure(fn, warmup=0, iters=options.iters, budget_s=options.teacher_budget_s, stop=stop,
                         on_call=bar(label))
        if prefix is not None:
            timing = with_shared_prefix(prefix, timing)
        timing.note = " ".join(filter(None, [SHARED_WARMUP, timing.note]))  # SHARED_WARMUP ends its sentence
        timings[name] = timing
    return timings


def with_shared_prefix(prefix: Timing, own: Timing) -> Timing:
    """A teacher mode's frame from its two parts timed apart in this run: the shared prefix pass's
    median plus each timed run of the mode's own passes. The prefix's runs are kept as a part."""
    median, cpu = prefix.stats.p50_ms, prefix.cpu.p50_ms if prefix.cpu else 0.0
    note = (f"frame = the shared prefix pass (p50 {median:,.1f} ms of {len(prefix.samples_ms)} run(s), timed once for "
            f"the three modes) + this mode's own passes (timed after it, {len(own.samples_ms)} run(s))")
    return Timing([median + ms for ms in own.samples_ms], own.warmup, own.iterations_requested,
                  [cpu + ms for ms in own.cpu_ms], {"prefix_ms": list(prefix.samples_ms), **own.parts},
                  "; ".join(filter(None, [note, own.note])), own.stop_rule, own.stopped_by_rule)


def run_notes(options: ProfileOptions, target, eager_reason: str | None, eager: EagerDriving | None, load: dict) -> list[str]:
    """What a reader of the numbers must know about how this run was made."""
    notes = list(options.notes)
    if eager_reason:
        notes.append(eager_reason)
    elif not eager.matches_bundle:
        notes.append(f"--ckpt {options.checkpoint} is not the checkpoint this bundle was exported from: "
                     f"the eager baseline runs other weights of the same shape")
    if target.spin:
        notes.append(f"target {target.name} spins its workers, so CPU time is no measure of work: no per-CPU-second "
                     f"fractions (--provider cpu-shared gives them)")
    if target.note:
        notes.append(f"target {target.name}: {target.note}")
    if load["others_cpu_share"] and load["others_cpu_share"] > 0.05:
        notes.append(f"other processes used {load['others_cpu_share']:.0%} of the machine's CPU time during the run: "
                     f"latencies are slower than on an idle machine")
    return notes


def graph_costs(student: StudentModes, teacher: TeacherModes | None) -> dict:
    """GFLOPs per driving frame and weight bytes per decode step, per model."""
    costs = {"student": {"driving_gflops": efficiency.driving_gflops(student.bundle.config),
                         "decode_weight_bytes": efficiency.weight_bytes_per_step(student.bundle.path("decoder"))}}
    if teacher is not None:
        costs["teacher"] = {"driving_gflops": efficiency.driving_gflops(teacher.bundle.config),
                            "decode_weight_bytes": efficiency.weight_bytes_per_step(teacher.bundle.path("decoder"))}
    return costs


def trace_graphs(options: ProfileOptions, target, threads: int, with_teacher: bool, progress) -> dict:
    """onnxruntime profiler files per graph in trace_dir, and their per-operator summaries.

    Fresh sessions with the profiler on; each graph's first run(s) are warm-up and skipped.
    """
    out = Path(options.trace_dir)
    out.mkdir(parents=True, exist_ok=True)
    progress(f"trace into {out}")
    runs = min(options.iters, 10)
    student = StudentModes(options.bundle, target, threads, profile_prefix=str(out / "student"))
    s = student.scene
    for _ in range(options.warmup + runs):
        plan = student.driving.step(s.frame, s.speed, s.target_points, keep_visual_tokens=True)
    for _ in range(2):  # the first commentary is warm-up
        student.language.generate(plan.visual_tokens[None], max_new_tokens=options.tokens, stop_ids=())
    sessions = {f"student_{name}": session for name, session in student.sessions().items()}
    skips = {"student_driving": options.warmup, "student_resampler": 1, "student_decoder": options.tokens}
    if with_teacher:
        teacher = TeacherModes(options.teacher, target, threads, profile_prefix=str(out / "teacher"))
        for _ in range(2):  # the first is warm-up: one prefix, two decoder passes, one heads run each
            teacher.vision()()
        sessions.update({f"teacher_{name}": session for name, session in teacher.sessions().items()})
        skips.update({"teacher_prefix": 1, "teacher_decoder": 2, "teacher_waypoint_heads": 1})
    summaries = {}
    for name, session in sessions.items():
        final = out / f"{name}.json"
        shutil.move(session.end_profiling(), final)
        summaries[name] = summarize_trace(final, skip_runs=skips[name]).to_json()
    return {"dir": str(out), "graphs": summaries}
