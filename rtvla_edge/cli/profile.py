"""`rtvla-edge profile`: latency per mode against the teacher, on the same runtime (Table 1)."""

from __future__ import annotations

import click

from rtvla_edge.cli.common import ckpt_option, emit, json_option, profile_option, progress


@click.command("profile")
@click.argument("bundles", metavar="BUNDLE [BUNDLE...]", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option("--teacher", type=click.Path(file_okay=False),
              help="A teacher bundle (exported from a simlingo or simlingo-tiny checkpoint), measured in the same run.")
@profile_option("--teacher-profile",
                help="Instead of --teacher: init and export this teacher profile (seed 0) into the cache, then use it.")
@ckpt_option("The student's checkpoint, for the PyTorch eager baseline of its driving branch.", required=False)
@click.option("--provider", default="cpu", show_default=True, metavar="TARGET",
              help="Target profile: cpu, cpu-shared, cuda, tensorrt, openvino, openvino-bf16 "
                   "(rtvla_edge/profiles/targets), or a target .toml.")
@click.option("--warmup", default=3, show_default=True, type=click.IntRange(0), help="Untimed runs before each mode.")
@click.option("--iters", default=20, show_default=True, type=click.IntRange(1),
              help="Timed runs per mode (with --stop-within: the most a mode may take).")
@click.option("--stop-within", type=click.FloatRange(min=0, min_open=True, max=1), metavar="FRACTION",
              help="End a mode's runs once its median's 95%% interval lies within this fraction of it (e.g. 0.02); "
                   "the report says how many runs each figure rests on.")
@click.option("--teacher-frames", type=click.Choice(["shared-prefix", "whole"]), default="shared-prefix",
              show_default=True,
              help="shared-prefix: the teacher's prefix pass (InternViT) is timed once for its three modes and each "
                   "mode's frame is its median plus the mode's own passes; whole: every teacher frame timed whole.")
@click.option("--tokens", default=32, show_default=True, type=click.IntRange(1),
              help="Commentary tokens per vision+language run (stop ids disabled: exactly this many).")
@click.option("--threads", type=click.IntRange(1), help="Intra-op threads [default: the target's, else physical cores].")
@click.option("--teacher-budget", default=120.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Seconds per teacher mode; a mode that would overrun measures fewer runs and says so.")
@click.option("--markdown", type=click.Path(dir_okay=False), help="Also write the report as Markdown tables.")
@click.option("--plot", type=click.Path(dir_okay=False), help="Also write latency distributions per mode (PNG).")
@click.option("--trace", "trace_dir", type=click.Path(file_okay=False),
              help="Also write onnxruntime profiler traces per graph here, with a top-ops table.")
@json_option
def profile_cmd(bundles, teacher, teacher_profile, checkpoint, provider, warmup, iters, stop_within, teacher_frames,
                tokens, threads, teacher_budget, markdown, plot, trace_dir, as_json) -> None:
    """Measure latency per mode against the teacher on the same runtime (the paper's Table 1).

    Student vision-only and vision+language, the teacher as shipped, KV-cached and vision-only,
    a PyTorch eager baseline, prefill and per-token decode times, and the fraction of this
    machine's measured GEMM and memory-bandwidth limits each graph reaches. Several student
    bundles (fp32, int8, int4 ...) get one row each, timed side by side in the same run; the
    first is profiled in full.

    \b
    rtvla-edge profile bundle --teacher teacher_bundle --ckpt ckpt.pt
    rtvla-edge profile bundle bundle-int8 bundle-int4 --teacher-profile simlingo --json
    rtvla-edge profile bundle --teacher-profile simlingo --tokens 16 --iters 10 --plot latency.png
    rtvla-edge profile bundle --provider cuda --json > profile.json
    rtvla-edge profile bundle --provider openvino-bf16 --json > profile-openvino.json
    """
    from pathlib import Path

    from rtvla_edge.profiling.harness import ProfileOptions, run_profile
    from rtvla_edge.profiling.plot import plot_latencies
    from rtvla_edge.profiling.progress import ProgressBar
    from rtvla_edge.profiling.report import render_markdown, render_text

    if teacher and teacher_profile:
        raise click.UsageError("give --teacher or --teacher-profile, not both")
    if teacher_profile:
        from rtvla_edge.exporters.cache import cached_artefacts

        teacher = cached_artefacts(teacher_profile, progress=progress).bundle
    bundle = bundles[0]
    options = ProfileOptions(bundle=bundle, teacher=teacher, checkpoint=checkpoint, provider=provider, warmup=warmup,
                             iters=iters, tokens=tokens, threads=threads, teacher_budget_s=teacher_budget,
                             teacher_frames=teacher_frames, stop_within=stop_within, trace_dir=trace_dir)
    report = run_profile(options, progress=progress, bar=ProgressBar())
    if len(bundles) > 1:
        from rtvla_edge.profiling.students import student_rows, teacher_timings_of
        from rtvla_edge.profiling.timing import StopRule
        from rtvla_edge.runtime.targets import load_target

        progress(f"time {len(bundles)} student bundles side by side")
        report["students"] = student_rows(list(bundles), load_target(provider), report["settings"]["threads"],
                                          warmup=warmup, iters=iters, tokens=tokens,
                                          teacher_timings=teacher_timings_of(report),
                                          stop=None if stop_within is None else StopRule(stop_within),
                                          bar=ProgressBar())
    if markdown:
        Path(markdown).write_text(render_markdown(report))
        progress(f"wrote {markdown}")
    if plot:
        progress(f"wrote {plot_latencies(report, plot)}")
    emit(report, as_json, render_text(report))
