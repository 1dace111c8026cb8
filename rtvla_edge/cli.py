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

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_PARITY = 3


class _Main(click.Group):
    """Turns library errors into a clean message and an exit code (or a traceback under --debug)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except RtvlaError as exc:
            if ctx.meta.get("rtvla_edge.debug"):
                raise
            click.echo(f"error: {exc}", err=True)
            ctx.exit(EXIT_PARITY if isinstance(exc, ParityError) else EXIT_ERROR)


@click.group(cls=_Main)
@click.option("--debug", is_flag=True, help="Show the full traceback on errors.")
@click.version_option(rtvla_edge.__version__, prog_name="rtvla-edge")
@click.pass_context
def main(ctx: click.Context, debug: bool) -> None:
    """Take a distilled RT-VLA driving model from a PyTorch checkpoint to a car.

    \b
    rtvla-edge profiles
    rtvla-edge init --profile rtvla-tiny -o ckpt.pt --seed 0
    rtvla-edge info ckpt.pt
    """
    ctx.meta["rtvla_edge.debug"] = debug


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
@click.option("--seed", default=0, show_default=True, type=int, help="Seed for the random initialisation.")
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
    from rtvla_edge.checkpoint import describe, load_checkpoint

    info = describe(load_checkpoint(checkpoint, profile=profile))
    lines = [f"{info['path']}: {info['kind']} ({info['source_format']} format), "
             f"{info['parameters'] / 1e6:.2f}M parameters ({info['parameters']:,})"]
    lines += [f"  {k:<10} {v}" for k, v in info["architecture"].items()]
    lines.append("metadata:")
    lines += [f"  {k:<20} {v}" for k, v in info["metadata"].items()] or ["  (none)"]
    lines.append(f"tokenizer: {'included' if info['tokenizer'] else 'none'}")
    emit(info, as_json, "\n".join(lines))


@main.command("export")
@click.argument("checkpoint", type=click.Path(dir_okay=False))
@click.option("-o", "--output", default="bundle", show_default=True, type=click.Path(file_okay=False),
              help="Bundle directory to write.")
@profile_option(help="Architecture of a Lightning checkpoint or bare state dict (built-in name or .toml).")
@click.option("--opset", default=18, show_default=True, type=click.IntRange(17, 23), help="ONNX opset.")
@click.option("--images", type=click.Path(file_okay=False), help="Folder of camera frames for parity (default: synthetic scenes).")
@click.option("--tokenizer", type=click.Path(dir_okay=False), help="A Hugging Face tokenizer.json to ship in the bundle.")
@click.option("--samples", default=4, show_default=True, type=click.IntRange(1, 256), help="Parity samples.")
@click.option("--force", is_flag=True, help="Replace an existing, non-empty output directory.")
@json_option
def export_cmd(checkpoint, output, profile, opset, images, tokenizer, samples, force, as_json) -> None:
    """Export a checkpoint to a verified deployment bundle (ONNX graphs + manifest).

    The bundle appears only if every graph exported, passed onnx.checker and passed parity
    against the checkpoint; otherwise nothing is written and the exit code says why
    (1 error, 3 parity failure).

    \b
    rtvla-edge export ckpt.pt -o bundle
    rtvla-edge export ckpt.pt -o bundle --tokenizer tokenizer.json --images frames/ --force
    """
    from rtvla_edge.bundle import export_bundle
    from rtvla_edge.parity import format_report

    result = export_bundle(checkpoint, output, profile=profile, opset=opset, images=images, tokenizer=tokenizer,
                           samples=samples, force=force, progress=progress)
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
@json_option
def validate_cmd(bundle, checkpoint, profile, samples, images, as_json) -> None:
    """Prove a bundle computes what its checkpoint computes (tensors and greedy tokens).

    Exit 0 when parity holds, 3 when it ran and failed, 1 on an error (e.g. a tampered bundle).
    The JSON report is also saved under BUNDLE/reports/.

    \b
    rtvla-edge validate bundle --ckpt ckpt.pt
    rtvla-edge validate bundle --ckpt ckpt.pt --samples 16 --images frames/ --json
    """
    from rtvla_edge.bundle import validate_bundle
    from rtvla_edge.parity import format_report

    result = validate_bundle(bundle, checkpoint, profile=profile, samples=samples, images=images, progress=progress)
    data = {**result.report.to_json(), "report_file": str(result.saved),
            "checkpoint_matches_export": result.checkpoint_matches}
    emit(data, as_json, format_report(result.report) + f"\nreport saved to {result.saved}")
    if not result.report.passed:
        raise ParityError("validate: parity failed: " + "; ".join(result.report.failures()), result.report)


def _table(header: list[str], rows: list[list[str]], right: set[int] = frozenset()) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def fmt(row):
        cells = [str(c).rjust(w) if i in right else str(c).ljust(w) for i, (c, w) in enumerate(zip(row, widths))]
        return "  ".join(cells).rstrip()

    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *map(fmt, rows)])


if __name__ == "__main__":
    sys.exit(main())
