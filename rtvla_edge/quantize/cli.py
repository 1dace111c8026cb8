"""`rtvla-edge quantize` and the reduced-precision half of `rtvla-edge export --precision`.

The click functions stay thin: options in, a library call, the result out (rtvla_edge/cli.py's
conventions: stdout for results, stderr for progress, exit 3 when a gate fails).
"""

from __future__ import annotations

import click

from rtvla_edge.quantize.precision import CHOICES, INT8_WEIGHTS

precision_option = click.option(
    "--precision", default="fp32", show_default=True, metavar="|".join(CHOICES),
    callback=lambda ctx, param, value: _check_choice(value),
    help="Per-graph precision ladder: fp32, fp16 (GPU targets), int8, int4, or auto (measure here, keep the "
         "fastest per graph that passes --max-path-error / --min-token-agreement).")


def _check_choice(value: str) -> str:
    if value not in CHOICES:  # a usage error (exit 2), as click.Choice would give, with the ladder named
        raise click.BadParameter(f"unknown precision {value!r}: expected one of {', '.join(CHOICES)}",
                                 param_hint="--precision")
    return value


def quantize_options(command):
    """The options `export --precision` and `quantize` share, in the order --help shows them."""
    for option in reversed([
        click.option("--calibrate-images", type=click.Path(file_okay=False),
                     help="Folder of camera frames to calibrate the int8 driving graph on [default: seeded synthetic "
                          "scenes]; fewer readable frames than --calibration-samples is an error."),
        click.option("--calibration-samples", default=32, show_default=True, type=click.IntRange(1, 4096),
                     help="Frames the int8 driving graph is calibrated on."),
        click.option("--int8-weights", type=click.Choice(INT8_WEIGHTS), default="auto", show_default=True,
                     help="The int8 driving graph's weights: auto (7 bits where this CPU's int8 kernels would saturate "
                          "8 bits: AVX2 without VNNI), 7bit (runs exactly on any x86 CPU, for a mixed fleet) or 8bit "
                          "(VNNI/AMX CPUs only; refused where it would saturate)."),
        click.option("--target", default="cpu", show_default=True, metavar="TARGET",
                     help="Where the bundle will run (cpu, cuda, tensorrt or a target .toml): fp16 needs a GPU target."),
        click.option("--max-path-error", type=click.FloatRange(min=0, min_open=True), metavar="METRES",
                     help="auto: the largest path-waypoint error (max over samples) a graph may add, in metres."),
        click.option("--min-token-agreement", type=click.FloatRange(0, 1), metavar="F",
                     help="auto: the least greedy-token agreement with fp32 the decoder must keep (0..1) [default: "
                          "the profile's gate for each precision]."),
        click.option("--no-trained-judge", "trained_judge", is_flag=True, flag_value=False, default=True,
                     help="Skip the SmolLM2-135M trained-decoder judge of the language recipe (recorded as skipped)."),
    ]):
        command = option(command)
    return command


def run_quantized(*, source=None, checkpoint, output, precision, force, as_json, progress, emit, **options):
    """Export (source None) or derive (source = an fp32 bundle) a reduced-precision bundle; print it."""
    from rtvla_edge.errors import ParityError
    from rtvla_edge.quantize.gates import format_gates

    max_path_error, min_agreement = options.pop("max_path_error"), options.pop("min_token_agreement")
    if precision == "auto":
        from rtvla_edge.quantize.auto import choose_auto, format_table

        if max_path_error is None:
            raise click.UsageError("--precision auto needs --max-path-error METRES")
        if options.pop("reuse_graphs", None) is not None:
            raise click.UsageError("--reuse-graphs applies to a fixed precision; --precision auto builds its "
                                   "bundle from the graphs it measured")
        result, table = choose_auto(source, checkpoint, output, max_path_error=max_path_error,
                                    min_token_agreement=min_agreement, force=force, progress=progress, **options)
        click.echo(format_table(table), err=as_json)
    else:
        if max_path_error is not None or min_agreement is not None:
            raise click.UsageError("--max-path-error and --min-token-agreement apply to --precision auto; "
                                   "a fixed precision is held to its profile's gates")
        from rtvla_edge.quantize.bundle import export_quantized, quantize_bundle

        try:
            if source is None:
                result = export_quantized(checkpoint, output, precision=precision, force=force, progress=progress,
                                          **options)
            else:
                for option in ("opset", "tokenizer", "fuse_rope", "vocab"):
                    options.pop(option, None)
                result = quantize_bundle(source, output, precision=precision, checkpoint=checkpoint, force=force,
                                         progress=progress, **options)
        except ParityError as exc:
            if exc.report is not None and hasattr(exc.report, "checks"):
                click.echo(format_gates(exc.report), err=True)
            raise
        table = None
    files = result.manifest["files"]
    sizes = {name: (result.bundle / name).stat().st_size for name in files}
    data = {"bundle": str(result.bundle), "precision": result.manifest["precision"],
            "graph_precisions": result.manifest["graph_precisions"], "seconds": round(result.seconds, 2),
            "bytes": sizes, "gates": result.gates.to_json(), "auto": table}
    text = "\n".join([f"wrote {result.bundle} ({data['precision']}: "
                      + ", ".join(f"{g} {p}" for g, p in data["graph_precisions"].items())
                      + f") in {result.seconds:.1f} s"]
                     + [f"  {name:<24} {size / 1e6:9.2f} MB" for name, size in sizes.items()]
                     + [format_gates(result.gates)])
    emit(data, as_json, text)


@click.command("quantize")
@click.argument("bundle", type=click.Path(file_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False), help="New bundle directory.")
@click.option("--ckpt", "checkpoint", required=True, type=click.Path(dir_okay=False),
              help="The fp32 checkpoint BUNDLE was exported from: the gates' reference.")
@precision_option
@click.option("--profile", metavar="NAME_OR_TOML", help="Architecture of a Lightning checkpoint or bare state dict.")
@click.option("--samples", default=4, show_default=True, type=click.IntRange(1, 256), help="Gate samples.")
@click.option("--images", type=click.Path(file_okay=False), help="Folder of camera frames for the gates.")
@quantize_options
@click.option("--reuse-graphs", type=click.Path(file_okay=False), metavar="BUNDLE",
              help="A reduced bundle derived from the same BUNDLE: its graphs at the precisions needed here (made "
                   "from the same calibration and int8 weights) are copied, not converted again; the gates still "
                   "judge the result. int4 after int8 skips the driving graph's calibration and sweep.")
@click.option("--force", is_flag=True, help="Replace an existing, non-empty output directory.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
def quantize_cmd(bundle, output, checkpoint, precision, profile, samples, images, force, as_json, **options) -> None:
    """Derive a reduced-precision bundle from an fp32 bundle, proven by task-level gates.

    The new bundle appears only if every graph converted and every gate of its precision passed
    against the checkpoint (exit 3 otherwise, naming graph, metric and margin).

    \b
    rtvla-edge quantize bundle -o bundle-int8 --precision int8 --ckpt ckpt.pt
    rtvla-edge quantize bundle -o bundle-int4 --precision int4 --ckpt ckpt.pt --calibrate-images frames/
    rtvla-edge quantize bundle -o bundle-auto --precision auto --max-path-error 0.1 --ckpt ckpt.pt
    """
    from rtvla_edge.cli import emit, progress

    if precision == "fp32":
        raise click.UsageError("BUNDLE is fp32 already: pick --precision fp16, int8, int4 or auto")
    run_quantized(source=bundle, checkpoint=checkpoint, output=output, precision=precision, force=force,
                  as_json=as_json, progress=progress, emit=emit, profile=profile, samples=samples, images=images,
                  **options)
