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


trusted_key_option = click.option(
    "--trusted-key", "trusted_keys", multiple=True, type=click.Path(dir_okay=False),
    callback=lambda ctx, param, value: list(value) or None,  # None: the signature is not checked
    help="Require a signature by this Ed25519 public key (repeatable); an unsigned bundle is refused.")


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
             if v is not None and k not in ("calibration_samples", "target", "trained_judge")
             and (k, v) != ("int8_weights", "auto")]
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
@trusted_key_option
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
from rtvla_edge.fleet.cli import explain_cmd  # noqa: E402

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
@trusted_key_option
@json_option
def drive_cmd(input_path, bundle, out, jsonl, speed, target_points, fps, providers, allow_downgrade, force,
              record, record_max_frames, trusted_keys, as_json) -> None:
    """Drive a bundle over a video or a folder of frames (open loop): plans per frame, annotated video.

    Every frame gets the same ego speed and target points. One line per frame on stdout (JSON with
    --json); progress and the timing summary on stderr. Outputs appear only if the whole input ran.

    \b
    rtvla-edge drive run.mp4 --bundle bundle -o annotated.mp4
    rtvla-edge drive frames/ --bundle bundle --json --speed 8 > plans.jsonl
    rtvla-edge drive run.mp4 --bundle bundle --record incident-log/   # then: rtvla-edge explain incident-log/
    rtvla-edge drive run.mp4 --bundle bundle --trusted-key signing.pub   # only a bundle that key signed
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
                    record_max_frames=record_max_frames, trusted_keys=trusted_keys)
    latency = summary.latency_ms
    progress(f"drive: {summary.frames} frames in {summary.seconds:.1f} s on {', '.join(summary.providers)}; "
             f"latency p50 {latency['p50_ms']:.1f} / p99 {latency['p99_ms']:.1f} / max {latency['max_ms']:.1f} ms; "
             f"{summary.deadline_misses} over the {summary.deadline_ms:g} ms deadline"
             + "".join(f"; wrote {path}" for path in (summary.video, summary.jsonl, summary.log) if path)
             + (f" (its first {summary.log_dropped} frames dropped: --record-max-frames)" if summary.log_dropped else ""))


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
from rtvla_edge.distill.cli import distill_cmd, distill_data_cmd  # noqa: E402
from rtvla_edge.interchange.cli import import_cmd  # noqa: E402
from rtvla_edge.profiling.cli import profile_cmd  # noqa: E402

main.add_command(demo_cmd)
main.add_command(distill_cmd)
main.add_command(distill_data_cmd)
main.add_command(import_cmd)
main.add_command(profile_cmd)

if __name__ == "__main__":
    sys.exit(main())
