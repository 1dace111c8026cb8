"""`rtvla-edge import`: published weights in (a thin front over `interchange.import_weights`)."""

from __future__ import annotations

import click

from rtvla_edge.cli.common import emit, force_option, json_option, profile_option, progress, seed_option


@click.command("import")
@click.argument("source", type=click.Path())
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Checkpoint file to write.")
@profile_option(help="Architecture to fill (built-in name or .toml); its dims are checked against the source's.")
@click.option("--into", type=click.Path(dir_okay=False),
              help="Checkpoint whose architecture to fill and whose other parts to keep.")
@click.option("--part", type=click.Choice(["vision", "decoder", "teacher"]),
              help="Which part the source fills (default: what the format holds).")
@seed_option("Seed for the parts neither source nor --into gives.")
@force_option("an existing output file")
@json_option
def import_cmd(source, output, profile, into, part, seed, force, as_json) -> None:
    """Import published weights (GGUF, Hugging Face, timm EVA-02, InternVL2, SimLingo) as a checkpoint.

    The format is detected from the source and printed. Every source tensor is used or listed as
    dropped; the checkpoint records the source format, file hashes and which parts were seeded.

    \b
    rtvla-edge import SmolLM2-135M-Instruct.Q4_1.gguf -o smollm2-student.pt --profile rtvla-smollm2
    rtvla-edge import Qwen2-0.5B/ -o teacher.pt --profile simlingo --part decoder
    rtvla-edge import eva02_small.safetensors -o student.pt --into smollm2-student.pt
    """
    from rtvla_edge.interchange import import_weights

    result = import_weights(source, output, profile=profile, into=into, part=part, seed=seed, force=force,
                            progress=progress)
    record = result.metadata["import"]
    data = {"path": str(result.path), "format": result.source.format, "detected": result.source.description,
            "imported": result.imported, "seeded": result.seeded, "kept": result.kept,
            "tensors": {"source": result.source.tensor_count, "used": result.used, "dropped": len(result.dropped)},
            "dropped": result.dropped, "widened_to_fp32": result.widened, "files": record["files"],
            "architecture_from": record["architecture_from"], "tokenizer": result.source.tokenizer_json is not None}
    lines = [f"wrote {result.path}: {', '.join(result.imported)} from {result.source.format} "
             f"({record['architecture_from']})",
             f"  detected   {result.source.description}",
             f"  tensors    {result.source.tensor_count} in source: {result.used} used, {len(result.dropped)} dropped"]
    lines += [f"    dropped  {k}: {why}" for k, why in result.dropped.items()]
    lines += [f"  widened    {n} {dtype} tensor(s) to float32" for dtype, n in result.widened.items()]
    lines += [f"  note       {note}" for note in result.source.notes]
    lines.append(f"  seeded     {', '.join(result.seeded) or 'nothing'}" + (f" (seed {seed})" if result.seeded and not into else ""))
    if result.kept:
        lines.append(f"  kept       {', '.join(result.kept)} from {into}")
    lines.append(f"  tokenizer  {'from the source' if data['tokenizer'] else 'none in the source'}")
    emit(data, as_json, "\n".join(lines))
