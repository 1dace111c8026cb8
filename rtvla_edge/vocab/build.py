"""Building a vocabulary from what a driving model says, and measuring its coverage.

The ids come in groups, each recorded in the file's "kept" section:

    special  the tokenizer's special tokens that exist in the model (<|im_start|>, <|im_end|>, ...)
    stop     the model's stop ids            (always: a decoder that cannot stop runs to max tokens)
    prompt   the model's commentary prompt   (always: a pruned graph reads only kept ids)
    bytes    the byte-level base alphabet    (256 ids: any string stays spellable; --no-bytes drops them)
    text     ids seen at least --min-count times in the source text or commentary targets
    added    --add-ids
    fill     --fill-to N: the tokenizer's lowest-ranked (earliest-merged, commonest) printable-ASCII
             tokens not yet kept, until the set holds N ids: headroom for words the source lacks

Text files are read one line per utterance (a commentary or an answer), each encoded on its own
as the decoder would emit it after "assistant\\n": the first word without a leading space.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Iterable

from rtvla_edge.core.errors import VocabError
from rtvla_edge.runtime.tokenizer import TokenizerInfo
from rtvla_edge.runtime.vocabulary import Vocabulary


def read_lines(paths: Iterable) -> list[str]:
    """The non-empty lines of text files (one utterance each)."""
    lines = []
    for path in map(Path, paths):
        if not path.is_file():
            raise VocabError(f"text {path}: expected a text file, found {'a directory' if path.is_dir() else 'nothing'}")
        try:
            lines += [line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
        except UnicodeDecodeError as exc:
            raise VocabError(f"text {path}: expected UTF-8 text ({exc})") from None
    return lines


def data_folder_commentary(directory) -> list[list[int]]:
    """The commentary targets (answer ids before the padding) of a distillation data folder."""
    from rtvla_edge.distill.data import DataFolder

    return [ids.tolist() for ids in DataFolder(directory).commentary_ids()]


def source_sequences(paths: Iterable, tokenizer: TokenizerInfo) -> list[list[int]]:
    """Token id sequences of text files and distillation data folders (a folder holding index.json)."""
    sequences = []
    for path in map(Path, paths):
        if path.is_dir():
            sequences += data_folder_commentary(path)
        else:
            sequences += tokenizer.encode_lines(read_lines([path]))
    return sequences


def describe_inputs(paths: Iterable) -> list[dict]:
    """Each input's path and a hash of its content (index.json for a data folder)."""
    from rtvla_edge.core.paths import sha256_file

    out = []
    for path in map(Path, paths):
        target = path / "index.json" if path.is_dir() else path
        out.append({"path": str(path), "kind": "distill-data" if path.is_dir() else "text",
                    "sha256": sha256_file(target)})
    return out


def build_vocabulary(sequences: list[list[int]], tokenizer: TokenizerInfo, *, prompt_ids, stop_ids,
                     model_vocab_size: int, add_ids=(), min_count: int = 1, fill_to: int | None = None,
                     keep_bytes: bool = True, source: dict | None = None) -> Vocabulary:
    """The kept ids of `sequences` (token ids of what the model says) plus the groups every
    vocabulary keeps; see the module docstring."""
    limit = min(model_vocab_size, tokenizer.size)
    where = f"the model ({model_vocab_size} ids) and tokenizer {tokenizer.path} ({tokenizer.size} ids)"
    for name, ids in (("--add-ids", add_ids), ("prompt ids", prompt_ids), ("stop ids", stop_ids)):
        beyond = sorted({int(i) for i in ids if not 0 <= int(i) < limit})
        if beyond:
            raise VocabError(f"{name} {beyond}: outside {where}")
    counts = Counter(token for sequence in sequences for token in sequence)
    beyond = sorted(i for i in counts if i >= limit)
    if beyond:
        raise VocabError(f"source text encodes to ids {beyond[:8]} outside {where}")
    if min_count < 1:
        raise VocabError(f"--min-count {min_count}: expected >= 1")
    groups = {
        "special": [i for i in tokenizer.special_ids() if i < model_vocab_size],
        "stop": sorted({int(i) for i in stop_ids}),
        "prompt": sorted({int(i) for i in prompt_ids}),
        "bytes": tokenizer.byte_ids() if keep_bytes else [],
        "text": sorted(i for i, n in counts.items() if n >= min_count),
        "added": sorted({int(i) for i in add_ids}),
    }
    kept = set().union(*groups.values())
    fill = []
    if fill_to is not None:
        if fill_to > limit:
            raise VocabError(f"--fill-to {fill_to}: more ids than {where} hold")
        added = tokenizer.tokenizer.get_added_tokens_decoder()
        for token_id in range(limit):
            if len(kept) + len(fill) >= fill_to:
                break
            if token_id not in kept and token_id not in added and tokenizer.printable_ascii(token_id):
                fill.append(token_id)
    ids = tuple(sorted(kept.union(fill)))
    record = {name: (values if name in ("special", "stop", "prompt", "added") else len(values))
              for name, values in groups.items()}
    record.update({"min_count": min_count, "fill_to": fill_to, "fill": len(fill), "model_vocab_size": model_vocab_size})
    source = dict(source or {})
    source["sequences"], source["tokens"] = len(sequences), sum(counts.values())
    return Vocabulary(ids, tokenizer.sha256, tokenizer.size, kept=record, source=source)


def coverage(vocab: Vocabulary, sequences: list[list[int]], tokenizer: TokenizerInfo | None = None,
             show: int = 10) -> dict:
    """Share of the tokens of `sequences` inside the vocabulary, and the commonest ones outside."""
    kept = set(vocab.ids)
    counts = Counter(token for sequence in sequences for token in sequence)
    total = sum(counts.values())
    outside = Counter({token: n for token, n in counts.items() if token not in kept})
    missed = sum(outside.values())
    commonest = [{"id": token, "count": n, **({"text": tokenizer.tokenizer.decode([token])} if tokenizer else {})}
                 for token, n in outside.most_common(show)]
    return {"sequences": len(sequences), "tokens": total, "inside": total - missed,
            "share": (total - missed) / total if total else None,
            "sequences_fully_inside": sum(all(t in kept for t in s) for s in sequences),
            "commonest_outside": commonest}
