"""`rtvla-edge vocab build|coverage`: make a commentary vocabulary and measure it on held-out text."""

from __future__ import annotations

import dataclasses

import click

from rtvla_edge.cli.common import emit, force_option, json_option, profile_option, tokenizer_option


def _ids(ctx, param, value) -> tuple[int, ...]:
    if not value:
        return ()
    try:
        return tuple(int(v) for v in value.replace(" ", "").split(",") if v)
    except ValueError:
        raise click.BadParameter(f"expected comma-separated token ids, found {value!r}") from None


def _coverage_text(name: str, cov: dict) -> str:
    share = "n/a" if cov["share"] is None else f"{cov['share']:.3%}"
    lines = [f"{name}: {cov['inside']:,} of {cov['tokens']:,} tokens inside ({share}); "
             f"{cov['sequences_fully_inside']:,} of {cov['sequences']:,} utterances wholly inside"]
    if cov["commonest_outside"]:
        lines.append("  commonest outside: " + ", ".join(f"{o['id']} {o.get('text', '')!r} x{o['count']}"
                                                         for o in cov["commonest_outside"]))
    return "\n".join(lines)


@click.group("vocab")
def vocab_group() -> None:
    """Commentary vocabularies: prune the decoder's output table to what a driving model says."""


@vocab_group.command("build")
@click.argument("files", nargs=-1, type=click.Path(dir_okay=False))
@click.option("--from-text", "from_text", is_flag=True, help="Count the token ids of FILES (text, one utterance a line).")
@click.option("--from-data", "data_dir", type=click.Path(file_okay=False),
              help="Count the commentary targets of a distillation data folder (rtvla-edge distill-data).")
@tokenizer_option("The model's tokenizer.json.", required=True)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Vocabulary file to write.")
@profile_option(default="rtvla-small",
                help="The student whose prompt and stop ids are always kept and whose decoder bounds the ids.")
@click.option("--add-ids", callback=_ids, metavar="ID,ID,...", help="More ids to keep.")
@click.option("--min-count", default=1, show_default=True, type=click.IntRange(1),
              help="Keep a source id seen at least this many times.")
@click.option("--fill-to", type=click.IntRange(1), metavar="N",
              help="Then add the tokenizer's commonest printable-ASCII tokens (lowest BPE ranks) up to N ids.")
@click.option("--no-bytes", is_flag=True, help="Do not keep the 256 byte-level base tokens.")
@click.option("--held-out", multiple=True, type=click.Path(),
              help="Held-out text file or data folder: its coverage is measured and recorded (repeatable).")
@force_option("an existing output file")
@json_option
def vocab_build(files, from_text, data_dir, tokenizer, output, profile, add_ids, min_count, fill_to, no_bytes,
                held_out, force, as_json) -> None:
    """Build a vocabulary from text or a distillation data folder's commentary targets.

    Always keeps the tokenizer's special ids, the model's stop and prompt ids, and (unless
    --no-bytes) the byte-level base tokens. The file records each group, its inputs' hashes
    and the tokenizer's hash.

    \b
    rtvla-edge vocab build --from-text train.txt --tokenizer tokenizer.json -o vocab.json --held-out test.txt
    rtvla-edge vocab build --from-data data/ --tokenizer tokenizer.json -o vocab.json --fill-to 8192
    """
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.runtime.tokenizer import load_tokenizer
    from rtvla_edge.vocab.build import build_vocabulary, coverage, describe_inputs, source_sequences

    if bool(from_text) == bool(data_dir):
        raise click.UsageError("give either --from-text FILES... or --from-data DIR")
    if from_text and not files:
        raise click.UsageError("--from-text needs at least one text file")
    if data_dir and files:
        raise click.UsageError(f"--from-data reads a folder; drop the files {list(files)} or use --from-text")
    inputs = list(files) if from_text else [data_dir]
    config = load_profile(profile).config
    info = load_tokenizer(tokenizer)
    sequences = source_sequences(inputs, info)
    source = {"method": "text" if from_text else "distill-data", "inputs": describe_inputs(inputs),
              "tokenizer": str(tokenizer), "profile": profile}
    vocab = build_vocabulary(sequences, info, prompt_ids=config.language.prompt_ids,
                             stop_ids=config.language.stop_ids, model_vocab_size=config.decoder.vocab_size,
                             add_ids=add_ids, min_count=min_count, fill_to=fill_to, keep_bytes=not no_bytes,
                             source=source)
    if held_out:
        cov = coverage(vocab, source_sequences(held_out, info), info)
        vocab = dataclasses.replace(vocab, coverage={"inputs": describe_inputs(held_out), **cov})
    path = vocab.save(output, force=force)
    result = {"vocab": str(path), "size": len(vocab), "ids_sha256": vocab.sha256, "kept": vocab.kept,
              "source": vocab.source, "coverage": vocab.coverage}
    groups = ", ".join(f"{name} {len(v) if isinstance(v, list) else v}" for name, v in vocab.kept.items()
                       if name in ("special", "stop", "prompt", "bytes", "text", "added", "fill"))
    text = [f"wrote {path}: {len(vocab):,} ids ({groups}) from {vocab.source['tokens']:,} tokens of "
            f"{vocab.source['sequences']:,} utterances"]
    if vocab.coverage:
        text.append(_coverage_text("held-out coverage", vocab.coverage))
    emit(result, as_json, "\n".join(text))


@vocab_group.command("coverage")
@click.argument("vocab_file", metavar="VOCAB", type=click.Path(dir_okay=False))
@click.argument("held_out", nargs=-1, required=True, type=click.Path())
@tokenizer_option("The tokenizer the vocabulary was built with.", required=True)
@json_option
def vocab_coverage(vocab_file, held_out, tokenizer, as_json) -> None:
    """Share of the tokens of held-out text files or data folders inside a vocabulary.

    \b
    rtvla-edge vocab coverage vocab.json test.txt --tokenizer tokenizer.json
    """
    from rtvla_edge.runtime.tokenizer import load_tokenizer
    from rtvla_edge.runtime.vocabulary import load_vocabulary
    from rtvla_edge.vocab.build import coverage, source_sequences

    vocab = load_vocabulary(vocab_file)
    info = load_tokenizer(tokenizer)
    vocab.check_tokenizer(info.sha256, info.size, tokenizer)
    cov = coverage(vocab, source_sequences(held_out, info), info)
    emit({"vocab": vocab_file, "size": len(vocab), **cov}, as_json,
         _coverage_text(f"{vocab_file} ({len(vocab):,} ids)", cov))
