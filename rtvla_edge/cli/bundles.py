"""`rtvla-edge export`, `quantize`, `validate`: making bundles and proving them."""

from __future__ import annotations

import click

from rtvla_edge.cli.common import (ARCHITECTURE_HELP, EXPORT_OPSETS, ckpt_option, emit, file_sizes, force_option,
                                   images_option, json_option, precision_option, profile_option, progress,
                                   quantize_options, samples_option, text_option, tokenizer_option,
                                   trained_judge_option, trusted_key_option, vocab_option)
from rtvla_edge.core.errors import ParityError
from rtvla_edge.runtime.gated_targets import GATED_ON

# Reduced-precision options with a default that an fp32 export ignores; any other one given is a usage error.
_IGNORED_AT_FP32 = ("calibration_samples", "target", "trained_judge", "text")


def gated_per_target(target: str) -> bool:
    """--target names a backend the bundle must be gated on itself (OpenVINO): even an fp32 bundle then
    goes through the precision passes, which run its gates there and record them."""
    from rtvla_edge.runtime.targets import gates_per_target, load_target

    return gates_per_target(load_target(target))


@click.command("export")
@click.argument("checkpoint", type=click.Path(dir_okay=False))
@click.option("-o", "--output", default="bundle", show_default=True, type=click.Path(file_okay=False),
              help="Bundle directory to write.")
@profile_option(help=ARCHITECTURE_HELP)
@click.option("--opset", default="18", show_default=True, type=click.Choice([str(v) for v in EXPORT_OPSETS]),
              callback=lambda ctx, param, value: int(value), help="ONNX opset (those both model kinds export with).")
@images_option("Folder of camera frames for parity (default: synthetic scenes).")
@tokenizer_option("A Hugging Face tokenizer.json to ship in the bundle.")
@samples_option("Parity samples.")
@force_option("an existing, non-empty output directory")
@click.option("--fuse-rope", is_flag=True,
              help="Fuse the student's EVA-02 RoPE into onnxruntime's RotaryEmbedding (faster; a graph for onnxruntime or OpenVINO).")
@click.option("--sign", "sign_key", type=click.Path(dir_okay=False),
              help="Sign the bundle with this Ed25519 private key (rtvla-edge keygen); writes manifest.sig.")
@vocab_option("A vocabulary (rtvla-edge vocab build) pruning the decoder's table to its ids; needs --tokenizer.")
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
    if precision != "fp32" or gated_per_target(quantize["target"]):
        return _run_quantized(checkpoint=checkpoint, output=output, precision=precision, force=force, as_json=as_json,
                              profile=profile, images=images, samples=samples, opset=opset, tokenizer=tokenizer,
                              fuse_rope=fuse_rope, sign=sign_key, vocab=vocab, **quantize)
    given = [f"--{k.replace('_', '-')}" for k, v in quantize.items()
             if v is not None and k not in _IGNORED_AT_FP32 and (k, v) != ("int8_weights", "auto")]
    if given:
        raise click.UsageError(f"{', '.join(given)} apply to a reduced precision; this export is --precision fp32")
    from rtvla_edge.exporters.bundle import export_bundle
    from rtvla_edge.validate.compare import format_report

    result = export_bundle(checkpoint, output, profile=profile, opset=opset, images=images, tokenizer=tokenizer,
                           samples=samples, force=force, fuse_rope=fuse_rope, sign=sign_key, vocab=vocab,
                           progress=progress)
    files = result.manifest["files"]
    data = {"bundle": str(result.bundle), "seconds": round(result.seconds, 2),
            "bytes": {name: (result.bundle / name).stat().st_size for name in files},
            "parity": result.report.to_json()}
    text = "\n".join([f"wrote {result.bundle} in {result.seconds:.1f} s", *file_sizes(result.bundle, files),
                      format_report(result.report)])
    emit(data, as_json, text)


@click.command("quantize")
@click.argument("bundle", type=click.Path(file_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False), help="New bundle directory.")
@ckpt_option("The fp32 checkpoint BUNDLE was exported from: the gates' reference.")
@precision_option
@profile_option(help="Architecture of a Lightning checkpoint or bare state dict.")
@samples_option("Gate samples.")
@images_option("Folder of camera frames for the gates.")
@quantize_options
@click.option("--reuse-graphs", type=click.Path(file_okay=False), metavar="BUNDLE",
              help="A reduced bundle derived from the same BUNDLE: its graphs at the precisions needed here (made "
                   "from the same calibration and int8 weights) are copied, not converted again; the gates still "
                   "judge the result. int4 after int8 skips the driving graph's calibration and sweep.")
@force_option("an existing, non-empty output directory")
@json_option
def quantize_cmd(bundle, output, checkpoint, precision, profile, samples, images, force, as_json, **options) -> None:
    """Derive a reduced-precision bundle from an fp32 bundle, proven by task-level gates.

    The new bundle appears only if every graph converted and every gate of its precision passed
    against the checkpoint (exit 3 otherwise, naming graph, metric and margin).

    \b
    rtvla-edge quantize bundle -o bundle-int8 --precision int8 --ckpt ckpt.pt
    rtvla-edge quantize bundle -o bundle-int4 --precision int4 --ckpt ckpt.pt --calibrate-images frames/
    rtvla-edge quantize bundle -o bundle-auto --precision auto --max-path-error 0.1 --ckpt ckpt.pt
    rtvla-edge quantize bundle -o bundle-int8-ov --precision int8 --target openvino-bf16 --ckpt ckpt.pt
    rtvla-edge quantize bundle -o bundle-ov --precision fp32 --target openvino-bf16 --ckpt ckpt.pt
    """
    if precision == "fp32" and not gated_per_target(options["target"]):
        raise click.UsageError("BUNDLE is fp32 already: pick --precision fp16, int8, int4 or auto, or gate it as it is "
                               "on an OpenVINO target with --target openvino or openvino-bf16")
    _run_quantized(source=bundle, checkpoint=checkpoint, output=output, precision=precision, force=force,
                   as_json=as_json, profile=profile, samples=samples, images=images, **options)


def _run_quantized(*, source=None, checkpoint, output, precision, force, as_json, **options):
    """Export (source None) or derive (source = an fp32 bundle) a reduced-precision bundle; print it."""
    from rtvla_edge.validate.gates import format_gates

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
    data = {"bundle": str(result.bundle), "precision": result.manifest["precision"],
            "graph_precisions": result.manifest["graph_precisions"], "seconds": round(result.seconds, 2),
            "bytes": {name: (result.bundle / name).stat().st_size for name in files},
            "gates": result.gates.to_json(), "auto": table, "gated_on": result.manifest.get(GATED_ON, {}),
            "target_gates": result.target_gates.to_json() if result.target_gates else None}
    on_targets = [f"gated on {', '.join(data['gated_on'])}: {format_gates(result.target_gates)}"] if result.target_gates else []
    text = "\n".join([f"wrote {result.bundle} ({data['precision']}: "
                      + ", ".join(f"{g} {p}" for g, p in data["graph_precisions"].items())
                      + f") in {result.seconds:.1f} s", *file_sizes(result.bundle, files), format_gates(result.gates),
                      *on_targets])
    emit(data, as_json, text)


@click.command("validate")
@click.argument("bundle", type=click.Path(file_okay=False))
@ckpt_option("The checkpoint to compare against.")
@profile_option(help=ARCHITECTURE_HELP)
@samples_option("Parity samples.")
@images_option("Folder of camera frames (default: synthetic scenes).")
@click.option("--report", "report_path", type=click.Path(dir_okay=False), help="Also write the JSON report to this file.")
@trusted_key_option
@text_option
@trained_judge_option("Reduced-precision bundles: skip the SmolLM2-135M trained-decoder judge (recorded as skipped).")
@click.option("--provider", metavar="TARGET",
              help="Run the bundle's sessions on this target (cpu, cuda, openvino, openvino-bf16, ... or a target "
                   ".toml) [default: onnxruntime CPU]. On OpenVINO the bundle is judged there: fp32 graphs by the "
                   "target's [gate], reduced ones by their precision's gates.")
@json_option
def validate_cmd(bundle, checkpoint, profile, samples, images, report_path, trusted_keys, text, trained_judge,
                 provider, as_json) -> None:
    """Prove a bundle computes what its checkpoint computes (tensors and greedy tokens).

    Exit 0 when parity holds, 3 when it ran and failed, 1 on an error (e.g. a tampered bundle).
    A reduced-precision bundle is held to the gates of its precision (--json: a `checks` list of
    graph, metric, value, limit, passed); a check on a model that cannot be judged (untrained
    weights) has passed null and does not fail the run. Reads the bundle only (a read-only,
    deployed bundle validates); --report saves the JSON report.

    \b
    rtvla-edge validate bundle --ckpt ckpt.pt
    rtvla-edge validate bundle --ckpt ckpt.pt --samples 16 --images frames/ --json --report parity.json
    rtvla-edge validate bundle --ckpt ckpt.pt --trusted-key signing.pub
    rtvla-edge validate bundle-int4 --ckpt ckpt.pt --text held-out.txt --json
    rtvla-edge validate bundle --ckpt ckpt.pt --provider openvino-bf16
    """
    from rtvla_edge.quantize.judge import trained_decoder_figures
    from rtvla_edge.validate.validation import validate_bundle

    result = validate_bundle(bundle, checkpoint, profile=profile, samples=samples, images=images,
                             report_path=report_path, trusted_keys=trusted_keys, progress=progress, text=text,
                             decoder_judge=trained_decoder_figures if trained_judge else None, target=provider)
    data = {**result.report.to_json(), "report_file": str(result.saved) if result.saved else None,
            "checkpoint_matches_export": result.checkpoint_matches, "target": result.target}
    saved = f"\nreport saved to {result.saved}" if result.saved else ""
    emit(data, as_json, result.text() + saved)
    if result.failed:
        raise ParityError(f"validate: {result.verdict} failed: " + "; ".join(result.report.failures()), result.report)
