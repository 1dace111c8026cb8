"""The `rtvla-edge` command line: a thin layer over the library modules.

Conventions (house-style.md): results to stdout, progress and warnings to stderr, `--json` for
machines. Exit codes: EXIT_OK 0, EXIT_ERROR 1 (any `RtvlaError`, printed as "error: ..."),
EXIT_USAGE 2 (click usage errors), EXIT_PARITY 3 (ran, but parity failed: `ParityError`).
`--debug` shows the traceback instead of the one-line message.

Adding a command: a function decorated with `@main.command()` whose first docstring line is the
help summary, options from the shared decorators below, logic in a library module, and output
through `emit(result, as_json, text)`.
"""

from __future__ import annotations

import json
import sys

import click

import rtvla_edge
from rtvla_edge.errors import ParityError, RtvlaError
from rtvla_edge.quantize.cli import precision_option, quantize_cmd, quantize_options, run_quantized
from rtvla_edge.vocab.cli import vocab_group

# Kept in step with rtvla_edge.bundle.OPSETS (a test checks), without importing the torch side here.
EXPORT_OPSETS = (18, 19, 20, 21, 22, 23)
SEED_RANGE = click.IntRange(0, 2**64 - 1)  # what torch.manual_seed takes

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_PARITY = 3


def _set_debug(ctx: click.Context, param, value: bool) -> None:
    if value:
        ctx.meta["rtvla_edge.debug"] = True  # ctx.meta is shared by the group and its commands


def debug_option(f):
    return click.option("--debug", is_flag=True, expose_value=False, is_eager=True, callback=_set_debug,
                        help="Show the full traceback on errors.")(f)


class _Main(click.Group):
    """Turns library errors into a clean message and an exit code (or a traceback under --debug).

    Every command also takes `--debug` itself, so it works after the command name as well as before.
    """

    def add_command(self, cmd: click.Command, name: str | None = None) -> None:
        debug_option(cmd)
        super().add_command(cmd, name)

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except RtvlaError as exc:
            if ctx.meta.get("rtvla_edge.debug"):
                raise
            click.echo(f"error: {exc}", err=True)
            ctx.exit(EXIT_PARITY if isinstance(exc, ParityError) else EXIT_ERROR)


@click.group(cls=_Main)
@debug_option
@click.version_option(rtvla_edge.__version__, prog_name="rtvla-edge")
def main() -> None:
    """Take a distilled RT-VLA driving model from a PyTorch checkpoint to a car.

    \b
    rtvla-edge profiles
    rtvla-edge init --profile rtvla-tiny -o ckpt.pt --seed 0
    rtvla-edge info ckpt.pt
    """


# --- shared options and output ---------------------------------------------------------------------
json_option = click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")


def profile_option(required: bool = False, help: str | None = None):
    return click.option(
        "--profile",
        required=required,
        metavar="NAME_OR_TOML",
        help=help or "A built-in model profile (see `rtvla-edge profiles`) or a profile .toml file.",
    )


def emit(result, as_json: bool, text: str) -> None:
    """The command's result on stdout: `result` as JSON, or `text` for people."""
    click.echo(json.dumps(result, indent=2) if as_json else text)


def progress(message: str) -> None:
    """Progress and warnings go to stderr, so stdout stays the result."""
    click.echo(message, err=True)


# --- commands -------------------------------------------------------------------------------------
@main.command("init")
@profile_option(required=True)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Checkpoint file to write.")
@click.option("--seed", default=0, show_default=True, type=SEED_RANGE,
              help="Seed for the random initialisation (0 to 2**64 - 1, what torch.manual_seed takes).")
@click.option("--force", is_flag=True, help="Replace an existing output file.")
@json_option
def init_cmd(profile: str, output: str, seed: int, force: bool, as_json: bool) -> None:
    """Write a seeded, randomly initialised (untrained) checkpoint of a profile.

    \b
    rtvla-edge init --profile rtvla-tiny -o tiny.pt --seed 0
    rtvla-edge init --profile my-student.toml -o student.pt --force
    """
    from rtvla_edge.checkpoint import init_checkpoint
    from rtvla_edge.stats import count_parameters

    loaded = init_checkpoint(profile, output, seed=seed, force=force)
    params = count_parameters(loaded.model)
    result = {"path": str(loaded.path), "profile": loaded.metadata["profile"], "kind": loaded.config.kind,
              "parameters": params, "seed": seed, "trained": False}
    emit(result, as_json, f"wrote {loaded.path}: {result['profile']} ({result['kind']}), "
                          f"{params / 1e6:.2f}M parameters, seed {seed}, random init (untrained)")


@main.command("profiles")
@json_option
def profiles_cmd(as_json: bool) -> None:
    """List the built-in model profiles with their size and cost.

    Parameters and GFLOPs are computed from the architecture (meta device, no weights): driving
    GFLOPs per camera frame at batch 1, decode GFLOPs per generated token.

    \b
    rtvla-edge profiles
    rtvla-edge profiles --json
    """
    from rtvla_edge.stats import profile_summaries

    rows = profile_summaries()
    emit(rows, as_json, _table(
        ["name", "kind", "params (M)", "driving GFLOPs/frame", "decode GFLOPs/token", "description"],
        [[r["name"], r["kind"], f"{r['parameters'] / 1e6:.1f}", f"{r['driving_gflops']:.3f}",
          f"{r['decode_gflops']:.3f}", r["description"]] for r in rows],
        right={2, 3, 4},
    ))


@main.command("info")
@click.argument("checkpoint", type=click.Path(dir_okay=False))
@profile_option(help="Architecture of a Lightning checkpoint or bare state dict (built-in name or .toml).")
@json_option
def info_cmd(checkpoint: str, profile: str | None, as_json: bool) -> None:
    """Show a checkpoint's architecture, metadata and parameter count.

    \b
    rtvla-edge info ckpt.pt
    rtvla-edge info lightning.ckpt --profile rtvla-small --json
    """
    from rtvla_edge.checkpoint import load_checkpoint
    from rtvla_edge.stats import describe

    info = describe(load_checkpoint(checkpoint, profile=profile))
    lines = [f"{info['path']}: {info['kind']} ({info['source_format']} format), "
             f"{info['parameters'] / 1e6:.2f}M parameters ({info['parameters']:,})"]
    lines += [f"  {k:<10} {v}" for k, v in info["architecture"].items()]
    lines.append("metadata:")
    plain = {k: v for k, v in info["metadata"].items() if k not in ("import", "import_history")}
    lines += [f"  {k:<20} {v}" for k, v in plain.items()] or ["  (none)"]
    if "import" in info["metadata"]:
        from rtvla_edge.interchange import provenance_lines

        lines += provenance_lines(info["metadata"])
    lines.append(f"tokenizer: {'included' if info['tokenizer'] else 'none'}")
    emit(info, as_json, "\n".join(lines))


@main.command("export")
@click.argument("checkpoint", type=click.Path(dir_okay=False))
@click.option("-o", "--output", default="bundle", show_default=True, type=click.Path(file_okay=False),
              help="Bundle directory to write.")
@profile_option(help="Architecture of a Lightning checkpoint or bare state dict (built-in name or .toml).")
@click.option("--opset", default="18", show_default=True, type=click.Choice([str(v) for v in EXPORT_OPSETS]),
              callback=lambda ctx, param, value: int(value), help="ONNX opset (those both model kinds export with).")
@click.option("--images", type=click.Path(file_okay=False), help="Folder of camera frames for parity (default: synthetic scenes).")
@click.option("--tokenizer", type=click.Path(dir_okay=False), help="A Hugging Face tokenizer.json to ship in the bundle.")
@click.option("--samples", default=4, show_default=True, type=click.IntRange(1, 256), help="Parity samples.")
@click.option("--force", is_flag=True, help="Replace an existing, non-empty output directory.")
@click.option("--fuse-rope", is_flag=True,
              help="Fuse the student's EVA-02 RoPE into onnxruntime's RotaryEmbedding (faster; onnxruntime-only graph).")
@click.option("--sign", "sign_key", type=click.Path(dir_okay=False),
              help="Sign the bundle with this Ed25519 private key (rtvla-edge keygen); writes manifest.sig.")
@click.option("--vocab", type=click.Path(dir_okay=False),
              help="A vocabulary (rtvla-edge vocab build) pruning the decoder's table to its ids; needs --tokenizer.")
@precision_option
@quantize_options
@json_option
def export_cmd(checkpoint, output, profile, opset, images, tokenizer, samples, force, fuse_rope, sign_key, vocab,
               precision, as_json, **quantize) -> None:
    """Export a checkpoint to a verified deployment bundle (ONNX graphs + manifest).

    The bundle appears only if every graph exported, passed onnx.checker and passed parity
    against the checkpoint (fp32: element tolerances; fp16/int8/int4: the task-level gates of
    that precision); otherwise nothing is written and the exit code says why (1 error, 3 parity
    or gate failure).

    \b
    rtvla-edge export ckpt.pt -o bundle
    rtvla-edge export ckpt.pt -o bundle --tokenizer tokenizer.json --images frames/ --force
    rtvla-edge export ckpt.pt -o bundle --sign signing.key
    rtvla-edge export ckpt.pt -o bundle-int8 --precision int8 --calibrate-images frames/
    rtvla-edge export ckpt.pt -o bundle-auto --precision auto --max-path-error 0.1
    rtvla-edge export ckpt.pt -o bundle --tokenizer tokenizer.json --vocab vocab.json --precision int4
    """
    from rtvla_edge.bundle import export_bundle
    from rtvla_edge.parity import format_report

    if precision != "fp32":
        return run_quantized(checkpoint=checkpoint, output=output, precision=precision, force=force, as_json=as_json,
                             progress=progress, emit=emit, profile=profile, images=images, samples=samples,
                             opset=opset, tokenizer=tokenizer, fuse_rope=fuse_rope, sign=sign_key, vocab=vocab,
                             **quantize)
    given = [f"--{k.replace('_', '-')}" for k, v in quantize.items()
             if v is not None and k not in ("calibration_samples", "target", "trained_judge")]
    if given:
        raise click.UsageError(f"{', '.join(given)} apply to a reduced precision; this export is --precision fp32")
    result = export_bundle(checkpoint, output, profile=profile, opset=opset, images=images, tokenizer=tokenizer,
                           samples=samples, force=force, fuse_rope=fuse_rope, sign=sign_key, vocab=vocab,
                           progress=progress)
    files = result.manifest["files"]
    sizes = {name: (result.bundle / name).stat().st_size for name in files}
    data = {"bundle": str(result.bundle), "seconds": round(result.seconds, 2), "bytes": sizes,
            "parity": result.report.to_json()}
    text = "\n".join([f"wrote {result.bundle} in {result.seconds:.1f} s"]
                     + [f"  {name:<24} {size / 1e6:9.2f} MB" for name, size in sizes.items()]
                     + [format_report(result.report)])
    emit(data, as_json, text)


@main.command("validate")
@click.argument("bundle", type=click.Path(file_okay=False))
@click.option("--ckpt", "checkpoint", required=True, type=click.Path(dir_okay=False), help="The checkpoint to compare against.")
@profile_option(help="Architecture of a Lightning checkpoint or bare state dict (built-in name or .toml).")
@click.option("--samples", default=4, show_default=True, type=click.IntRange(1, 256), help="Parity samples.")
@click.option("--images", type=click.Path(file_okay=False), help="Folder of camera frames (default: synthetic scenes).")
@click.option("--report", "report_path", type=click.Path(dir_okay=False), help="Also write the JSON report to this file.")
@click.option("--trusted-key", "trusted_keys", multiple=True, type=click.Path(dir_okay=False),
              help="Require a signature by this Ed25519 public key (repeatable).")
@click.option("--no-trained-judge", "trained_judge", is_flag=True, flag_value=False, default=True,
              help="Reduced-precision bundles: skip the SmolLM2-135M trained-decoder judge (recorded as skipped).")
@json_option
def validate_cmd(bundle, checkpoint, profile, samples, images, report_path, trusted_keys, trained_judge,
                 as_json) -> None:
    """Prove a bundle computes what its checkpoint computes (tensors and greedy tokens).

    Exit 0 when parity holds, 3 when it ran and failed, 1 on an error (e.g. a tampered bundle).
    Reads the bundle only (a read-only, deployed bundle validates); --report saves the JSON report.

    \b
    rtvla-edge validate bundle --ckpt ckpt.pt
    rtvla-edge validate bundle --ckpt ckpt.pt --samples 16 --images frames/ --json --report parity.json
    rtvla-edge validate bundle --ckpt ckpt.pt --trusted-key signing.pub
    """
    from rtvla_edge.bundle import validate_bundle
    from rtvla_edge.parity import format_report
    from rtvla_edge.runtime.manifest import open_bundle

    trusted_keys = list(trusted_keys) or None
    if open_bundle(bundle, trusted_keys).manifest["precision"] != "fp32":  # the gates of its own precision
        from rtvla_edge.quantize.bundle import validate_quantized
        from rtvla_edge.quantize.gates import format_gates

        result = validate_quantized(bundle, checkpoint, profile=profile, samples=samples, images=images,
                                    report_path=report_path, trusted_keys=trusted_keys,
                                    trained_judge=trained_judge, progress=progress)
        saved = f"\nreport saved to {result.saved}" if result.saved else ""
        emit({**result.report.to_json(), "report_file": str(result.saved) if result.saved else None,
              "checkpoint_matches_export": result.checkpoint_matches}, as_json, format_gates(result.report) + saved)
        if not result.report.passed:
            raise ParityError("validate: gate failed: " + "; ".join(result.report.failures()), result.report)
        return
    result = validate_bundle(bundle, checkpoint, profile=profile, samples=samples, images=images,
                             report_path=report_path, trusted_keys=trusted_keys, progress=progress)
    data = {**result.report.to_json(), "report_file": str(result.saved) if result.saved else None,
            "checkpoint_matches_export": result.checkpoint_matches}
    saved = f"\nreport saved to {result.saved}" if result.saved else ""
    emit(data, as_json, format_report(result.report) + saved)
    if not result.report.passed:
        raise ParityError("validate: parity failed: " + "; ".join(result.report.failures()), result.report)


providers_option = click.option(
    "--providers", default="cpu", show_default=True,
    callback=lambda ctx, param, value: tuple(name.strip() for name in value.split(",") if name.strip()),
    help="onnxruntime providers in priority order, comma-separated: cpu, cuda, tensorrt.")
downgrade_option = click.option(
    "--allow-downgrade", is_flag=True, help="Run on the next provider when a requested one does not load (logged).")

# Commands whose bodies live in their subpackage: imported here, after the shared options they use.
from rtvla_edge.fleet.cli import engine_from, engine_options, explain_cmd  # noqa: E402

main.add_command(explain_cmd)


@main.command("drive")
@click.argument("input_path", metavar="INPUT", type=click.Path())
@click.option("--bundle", required=True, type=click.Path(), help="The bundle directory to drive with.")
@click.option("-o", "--out", type=click.Path(), help="Annotated video to write (mp4v).")
@click.option("--jsonl", type=click.Path(), help="Also write the per-frame records to this JSON-lines file.")
@click.option("--speed", default=5.0, show_default=True, type=float, help="Ego speed given with every frame, m/s.")
@click.option("--target-points", default="10,0,30,0", show_default=True, metavar="X1,Y1,X2,Y2",
              help="The two route target points, metres, ego frame (x forward, y right).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True),
              help="Frame rate of the annotated video [default: the input video's; 20 for a folder].")
@providers_option
@downgrade_option
@click.option("--force", is_flag=True, help="Replace existing output files.")
@click.option("--record", type=click.Path(file_okay=False), metavar="LOG_DIR",
              help="Also write a recorder dump for `rtvla-edge explain` (the model then sees each frame's JPEG).")
@click.option("--record-max-frames", default=2000, show_default=True, type=click.IntRange(1),
              help="The recorder's bound: a longer input keeps its last frames.")
@json_option
def drive_cmd(input_path, bundle, out, jsonl, speed, target_points, fps, providers, allow_downgrade, force,
              record, record_max_frames, as_json) -> None:
    """Drive a bundle over a video or a folder of frames (open loop): plans per frame, annotated video.

    Every frame gets the same ego speed and target points. One line per frame on stdout (JSON with
    --json); progress and the timing summary on stderr. Outputs appear only if the whole input ran.

    \b
    rtvla-edge drive run.mp4 --bundle bundle -o annotated.mp4
    rtvla-edge drive frames/ --bundle bundle --json --speed 8 > plans.jsonl
    rtvla-edge drive run.mp4 --bundle bundle --record incident-log/   # then: rtvla-edge explain incident-log/
    """
    from rtvla_edge.drive import drive

    try:
        x1, y1, x2, y2 = (float(v) for v in target_points.split(","))
    except ValueError:
        raise click.BadParameter(f"expected X1,Y1,X2,Y2 in metres, found {target_points!r}",
                                 param_hint="--target-points") from None

    def show(record: dict) -> None:
        x, y = record["path"][-1]
        missed = "  DEADLINE MISSED" if record["deadline_missed"] else ""
        click.echo(json.dumps(record) if as_json else
                   f"{record['source']}: frame {record['frame_id']}, {record['latency_ms']:.1f} ms, "
                   f"path end ({x:.2f}, {y:.2f}) m{missed}")

    summary = drive(input_path, bundle, video=out, jsonl=jsonl, force=force, speed=speed,
                    target_points=((x1, y1), (x2, y2)), fps=fps, providers=providers,
                    allow_downgrade=allow_downgrade, on_frame=show, progress=progress, record=record,
                    record_max_frames=record_max_frames)
    latency = summary.latency_ms
    progress(f"drive: {summary.frames} frames in {summary.seconds:.1f} s on {', '.join(summary.providers)}; "
             f"latency p50 {latency['p50_ms']:.1f} / p99 {latency['p99_ms']:.1f} / max {latency['max_ms']:.1f} ms; "
             f"{summary.deadline_misses} over the {summary.deadline_ms:g} ms deadline"
             + "".join(f"; wrote {path}" for path in (summary.video, summary.jsonl, summary.log) if path)
             + (f" (its first {summary.log_dropped} frames dropped: --record-max-frames)" if summary.log_dropped else ""))


@main.command("profile")
@click.argument("bundles", metavar="BUNDLE [BUNDLE...]", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option("--teacher", type=click.Path(file_okay=False),
              help="A teacher bundle (exported from a simlingo or simlingo-tiny checkpoint), measured in the same run.")
@click.option("--teacher-profile", metavar="NAME",
              help="Instead of --teacher: init and export this teacher profile (seed 0) into the cache, then use it.")
@click.option("--ckpt", "checkpoint", type=click.Path(dir_okay=False),
              help="The student's checkpoint, for the PyTorch eager baseline of its driving branch.")
@click.option("--provider", default="cpu", show_default=True, metavar="TARGET",
              help="Target profile: cpu, cuda, tensorrt (rtvla_edge/profiles/targets), or a target .toml.")
@click.option("--warmup", default=3, show_default=True, type=click.IntRange(0), help="Untimed runs before each mode.")
@click.option("--iters", default=20, show_default=True, type=click.IntRange(1), help="Timed runs per mode.")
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
def profile_cmd(bundles, teacher, teacher_profile, checkpoint, provider, warmup, iters, tokens, threads,
                teacher_budget, markdown, plot, trace_dir, as_json) -> None:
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
    """
    from pathlib import Path

    from rtvla_edge.profiling.harness import ProfileOptions, run_profile
    from rtvla_edge.profiling.plot import plot_latencies
    from rtvla_edge.profiling.progress import ProgressBar
    from rtvla_edge.profiling.report import render_markdown, render_text

    if teacher and teacher_profile:
        raise click.UsageError("give --teacher or --teacher-profile, not both")
    if teacher_profile:
        from rtvla_edge.profiling.cache import cached_artefacts

        teacher = cached_artefacts(teacher_profile, progress=progress).bundle
    bundle = bundles[0]
    options = ProfileOptions(bundle=bundle, teacher=teacher, checkpoint=checkpoint, provider=provider, warmup=warmup,
                             iters=iters, tokens=tokens, threads=threads, teacher_budget_s=teacher_budget,
                             trace_dir=trace_dir)
    report = run_profile(options, progress=progress, bar=ProgressBar())
    if len(bundles) > 1:
        from rtvla_edge.profiling.students import student_rows, teacher_timings_of
        from rtvla_edge.profiling.targets import load_target

        progress(f"time {len(bundles)} student bundles side by side")
        report["students"] = student_rows(list(bundles), load_target(provider), report["settings"]["threads"],
                                          warmup=warmup, iters=iters, tokens=tokens,
                                          teacher_timings=teacher_timings_of(report), bar=ProgressBar())
    if markdown:
        Path(markdown).write_text(render_markdown(report))
        progress(f"wrote {markdown}")
    if plot:
        progress(f"wrote {plot_latencies(report, plot)}")
    emit(report, as_json, render_text(report))


@main.command("distill")
@click.option("--teacher", required=True, type=click.Path(dir_okay=False), help="The frozen teacher's checkpoint.")
@click.option("--student-profile", default="rtvla-small", show_default=True, metavar="NAME_OR_TOML",
              help="The student architecture (a new run starts from its seeded random init).")
@click.option("--data", "data_dir", required=True, type=click.Path(file_okay=False),
              help="A data folder written by `rtvla-edge distill-data`.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Student checkpoint to write; its training state goes to OUTPUT.state.")
@click.option("--stage", type=click.Choice(["1", "2", "onpolicy", "all"]), default="all", show_default=True,
              help="1: driving distillation, 2: language distillation, onpolicy: on-policy language fine-tuning.")
@click.option("--steps", default=1000, show_default=True, type=click.IntRange(1), help="Steps per stage.")
@click.option("--lr", default=1e-4, show_default=True, type=click.FloatRange(min=0, min_open=True))
@click.option("--batch", default=8, show_default=True, type=click.IntRange(1))
@click.option("--checkpoint-every", default=100, show_default=True, type=click.IntRange(1), help="Steps between checkpoints.")
@click.option("--rollout-tokens", type=click.IntRange(1), help="On-policy rollout length (default: the student's max_new_tokens).")
@click.option("--weight", "weights", multiple=True, metavar="NAME=VALUE",
              help="A loss weight or the KL temperature: gt, vision, query, waypoint, language_gt, kl, temperature.")
@click.option("--seed", default=0, show_default=True, type=SEED_RANGE, help="Student and projection init, batch order.")
@click.option("--resume", is_flag=True, help="Continue the run saved at OUTPUT (and OUTPUT.state).")
@click.option("--vocab", type=click.Path(dir_okay=False),
              help="Train the language stages over this vocabulary's ids only, as a bundle exported with it decodes.")
@click.option("--teacher-targets", type=click.Path(file_okay=False), metavar="OUT",
              help="Stored teacher targets (`distill-data --teacher-targets`): stages 1 and 2 read them, no teacher forward.")
@json_option
def distill_cmd(teacher, student_profile, data_dir, output, stage, steps, lr, batch, checkpoint_every, rollout_tokens,
                weights, seed, resume, vocab, teacher_targets, as_json) -> None:
    """Distil a student from a frozen teacher (driving, then language, then on-policy).

    Progress goes to stderr; the checkpoint is rewritten atomically every --checkpoint-every
    steps and at the end of each stage, and exports as it is.

    \b
    rtvla-edge distill-data --synthetic 64 -o data --student-profile rtvla-tiny --teacher-profile simlingo-tiny
    rtvla-edge init --profile simlingo-tiny -o teacher.pt
    rtvla-edge distill --teacher teacher.pt --student-profile rtvla-tiny --data data -o student.pt --steps 50
    rtvla-edge distill --teacher teacher.pt --student-profile rtvla-tiny --data data -o student.pt --steps 80 --resume
    """
    from rtvla_edge.distill.losses import parse_weights
    from rtvla_edge.distill.schedule import TrainOptions
    from rtvla_edge.distill.trainer import distill_files

    options = TrainOptions(steps=steps, lr=lr, batch=batch, checkpoint_every=checkpoint_every, seed=seed,
                           rollout_tokens=rollout_tokens, weights=parse_weights(weights))
    result = distill_files(teacher, student_profile, data_dir, output, stage, options, resume=resume, vocab_path=vocab,
                           teacher_targets=teacher_targets, progress=progress)
    last = {}
    for record in result.history:
        last[record.stage] = {"step": record.step, "loss": record.loss, **record.terms}
    data = {"checkpoint": str(result.checkpoint), "state": str(result.state), "steps_run": len(result.history),
            "seconds": round(sum(r.seconds for r in result.history), 2), "last": last}
    lines = [f"wrote {result.checkpoint} after {len(result.history)} step(s) in {data['seconds']} s"]
    lines += [f"  stage {name}: step {v['step']}, loss {v['loss']:.4g}" for name, v in last.items()]
    emit(data, as_json, "\n".join(lines))


@main.command("distill-data")
@click.option("--synthetic", "samples", type=click.IntRange(1), help="Number of synthetic samples to write.")
@click.option("-o", "--output", type=click.Path(file_okay=False), help="New data folder (with --synthetic).")
@click.option("--student-profile", default="rtvla-small", show_default=True, metavar="NAME_OR_TOML")
@click.option("--teacher-profile", default="simlingo", show_default=True, metavar="NAME_OR_TOML")
@click.option("--seed", default=0, show_default=True, type=SEED_RANGE)
@click.option("--teacher", type=click.Path(dir_okay=False), help="With --teacher-targets: the frozen teacher's checkpoint.")
@click.option("--data", "data_dir", type=click.Path(file_okay=False), help="With --teacher-targets: the data folder.")
@click.option("--teacher-targets", type=click.Path(file_okay=False), metavar="OUT",
              help="Run the teacher once per sample of --data and store its targets in this new folder.")
@click.option("--top-k", default=64, show_default=True, type=click.IntRange(1),
              help="Teacher logits kept per answer token (with their log-sum-exp); >= the vocabulary keeps whole rows.")
@click.option("--temperature", default=1.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="The KL temperature the targets are for (`distill --weight temperature=...`).")
@engine_options
@json_option
def distill_data_cmd(samples, output, student_profile, teacher_profile, seed, teacher, data_dir, teacher_targets, top_k,
                     temperature, engine, address, workers, threads, batch_size, as_json) -> None:
    """Write a synthetic distillation data folder, or the teacher's targets for one.

    --synthetic N -o DIR: frames, ego state, waypoints, commentary; images stored at the student's
    and the teacher's input sizes, so the folder fits that pair. --teacher T.pt --data DIR
    --teacher-targets OUT: the frozen teacher run once per sample (here or on Ray), stored for
    `distill --teacher-targets OUT`.

    \b
    rtvla-edge distill-data --synthetic 64 -o data --student-profile rtvla-tiny --teacher-profile simlingo-tiny
    rtvla-edge distill-data --teacher teacher.pt --data data --teacher-targets targets --student-profile rtvla-tiny
    rtvla-edge distill-data --teacher teacher.pt --data data --teacher-targets targets --engine ray --workers 4
    """
    if teacher_targets is not None:
        from rtvla_edge.fleet.cli import run_teacher_targets

        if samples is not None or output is not None:
            raise click.UsageError("--teacher-targets works on an existing --data folder; --synthetic/-o make one")
        return run_teacher_targets(teacher, data_dir, teacher_targets, student_profile, top_k, temperature,
                                   engine_from(engine, address, workers, threads, batch_size), as_json)
    if samples is None or output is None:
        raise click.UsageError("give --synthetic N -o DIR (a data folder) or --teacher, --data and --teacher-targets")
    from rtvla_edge.distill.data import SyntheticData, write_folder
    from rtvla_edge.distill.trainer import check_pair
    from rtvla_edge.profiles import load_profile

    student, teacher_cfg = load_profile(student_profile), load_profile(teacher_profile)
    check_pair(student.config, teacher_cfg.config, student_profile, teacher_profile)
    data = SyntheticData(samples, student.config, teacher_cfg.config, seed=seed)
    path = write_folder(output, data, source=f"synthetic seed {seed} for {student.name} / {teacher_cfg.name}")
    result = {"data": str(path), "samples": samples, "student_hw": list(student.config.preprocess.resize_hw),
              "teacher_hw": list(teacher_cfg.config.preprocess.resize_hw)}
    emit(result, as_json, f"wrote {path}: {samples} synthetic samples for {student.name} / {teacher_cfg.name}")


from rtvla_edge.signing.cli import keygen_cmd, sign_cmd  # noqa: E402 (registered after the group exists)

main.add_command(keygen_cmd)
main.add_command(sign_cmd)
main.add_command(quantize_cmd)
main.add_command(vocab_group)


def _table(header: list[str], rows: list[list[str]], right: set[int] = frozenset()) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def fmt(row):
        cells = [str(c).rjust(w) if i in right else str(c).ljust(w) for i, (c, w) in enumerate(zip(row, widths))]
        return "  ".join(cells).rstrip()

    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *map(fmt, rows)])


# Commands of the subpackages: their click functions live beside their library code.
from rtvla_edge.demo.cli import demo_cmd  # noqa: E402
from rtvla_edge.interchange.cli import import_cmd  # noqa: E402

main.add_command(demo_cmd)
main.add_command(import_cmd)

if __name__ == "__main__":
    sys.exit(main())
