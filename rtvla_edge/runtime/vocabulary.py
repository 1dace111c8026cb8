"""The vocabulary file: which token ids a pruned decoder keeps, how they were chosen, and hashes.

    {"format": "rtvla-edge/vocab", "format_version": 1,
     "ids": [0, 1, ..., 151645],            sorted, unique: position p of a pruned head is ids[p]
     "ids_sha256": "...",                   sha256 of the ids as comma-separated decimals
     "tokenizer": {"sha256": "...", "size": 151669},   the tokenizer the ids belong to
     "kept": {...}, "source": {...}, "coverage": {...} | null, "created": "...", "rtvla_edge": "0.1.0"}

Plain Python (json, hashlib): the embedded runtime reads the copy a bundle ships without torch or
the `tokenizers` package. The checks against a tokenizer and a model live here too, so that
`vocab build`, `export --vocab`, `distill --vocab` and the runner refuse the same files with the
same messages.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from rtvla_edge.core.errors import VocabError, VocabTokenizerError
from rtvla_edge.core.schema import Int, List, Object, String, check, nullable
from rtvla_edge.core.untrusted import contained, read_json

FORMAT = "rtvla-edge/vocab"
FORMAT_VERSION = 1
VOCAB_NAME = "vocab.json"  # the copy a bundle ships
# 151,669 ids (every id of Qwen2's tokenizer) take 1.1 MB; a file of more than 16 MiB is no vocabulary of ours.
MAX_VOCAB_BYTES = 16 << 20
GROUPS = Object({}, extra=True)  # kept / source / coverage: what the ids came from, reported, never acted on
SCHEMA = Object({"ids": List(Int(0)), "ids_sha256": String(),
                 "tokenizer": Object({"sha256": String(), "size": Int(1)}, extra=True)},
                {"kept": GROUPS, "source": GROUPS, "coverage": nullable(GROUPS)}, extra=True)


def ids_sha256(ids) -> str:
    return hashlib.sha256(",".join(str(int(i)) for i in ids).encode()).hexdigest()


@dataclass(frozen=True)
class Vocabulary:
    ids: tuple[int, ...]  # sorted, unique
    tokenizer_sha256: str
    tokenizer_size: int  # ids the tokenizer knows, added tokens included
    kept: dict = field(default_factory=dict)  # why each group of ids is in (special, stop, prompt, ...)
    source: dict = field(default_factory=dict)  # what the ids were counted from
    coverage: dict | None = None  # share of held-out tokens inside the set, when measured
    path: str | None = None  # where it was read from, for messages

    def __post_init__(self):
        fault = _first_fault(self.ids)
        if fault:
            raise VocabError(f"vocabulary {self.where}: ids must be a non-empty, sorted list of unique ints >= 0; "
                             f"{fault}")

    @property
    def where(self) -> str:
        return self.path or "(in memory)"

    @property
    def sha256(self) -> str:
        return ids_sha256(self.ids)

    def __len__(self) -> int:
        return len(self.ids)

    def to_json(self) -> dict:
        from rtvla_edge import __version__

        return {"format": FORMAT, "format_version": FORMAT_VERSION, "size": len(self.ids), "ids": list(self.ids),
                "ids_sha256": self.sha256,
                "tokenizer": {"sha256": self.tokenizer_sha256, "size": self.tokenizer_size},
                "kept": self.kept, "source": self.source, "coverage": self.coverage,
                "rtvla_edge": __version__}

    def save(self, path, force: bool = False) -> Path:
        """Write atomically (a temporary sibling renamed into place)."""
        path = Path(path)
        if path.exists() and not force:
            raise VocabError(f"vocabulary {path}: exists (pass --force to replace it)")
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.to_json()) + "\n")
        os.replace(tmp, path)
        return path

    # --- the contract -----------------------------------------------------------------------------
    def check_tokenizer(self, sha256: str, size: int, tokenizer: str) -> None:
        """The ids must belong to this tokenizer: same hash, and every id within its size."""
        if sha256 != self.tokenizer_sha256:
            raise VocabTokenizerError(
                f"vocabulary {self.where}: built with the tokenizer of sha256 {self.tokenizer_sha256[:16]}, "
                f"found {sha256[:16]} in {tokenizer}; rebuild the vocabulary with this tokenizer")
        self.check_within(size, f"tokenizer {tokenizer}")

    def check_within(self, size: int, what: str) -> None:
        beyond = [i for i in self.ids if i >= size]
        if beyond:
            raise VocabError(f"vocabulary {self.where}: ids {_some(beyond)} lie beyond the {size} ids "
                             f"(0..{size - 1}) of the {what}")

    def check_keeps(self, prompt_ids, stop_ids) -> None:
        """A pruned decoder must read its prompt and be able to emit every stop id."""
        kept = set(self.ids)
        missing_stop = sorted({int(i) for i in stop_ids} - kept)
        missing_prompt = sorted({int(i) for i in prompt_ids} - kept)
        parts = []
        if missing_stop:
            parts.append(f"stop ids {missing_stop}")
        if missing_prompt:
            parts.append(f"prompt ids {missing_prompt}")
        if parts:
            raise VocabError(f"vocabulary {self.where}: lacks {' and '.join(parts)}; the decoder must emit its "
                             f"stop ids and read its prompt (rebuild it with --profile for this model, or --add-ids)")

    @cached_property
    def _index(self) -> dict[int, int]:
        return {token: p for p, token in enumerate(self.ids)}

    def positions(self, ids, what: str) -> list[int]:
        """Token ids -> their positions in `ids`; an id outside the set is an error naming `what`."""
        index = self._index
        outside = [int(i) for i in ids if int(i) not in index]
        if outside:
            raise VocabError(f"{what}: ids {_some(outside)} are outside vocabulary {self.where} ({len(self)} ids)")
        return [index[int(i)] for i in ids]


def _first_fault(ids: tuple) -> str | None:
    """What breaks "a non-empty, sorted list of unique ints >= 0" first, naming the id; None if nothing."""
    if not ids:
        return "found none"
    for p, token in enumerate(ids):
        if isinstance(token, bool) or not isinstance(token, int):
            return f"ids[{p}] is {token!r}, not an int"
        if token < 0:
            return f"ids[{p}] = {token} is negative"
        if p and token == ids[p - 1]:
            return f"ids[{p}] = {token} repeats ids[{p - 1}]"
        if p and token < ids[p - 1]:
            return f"ids[{p}] = {token} comes after ids[{p - 1}] = {ids[p - 1]} (unsorted)"
    return None


def _some(values: list[int], limit: int = 8) -> str:
    """[a, b, c] or, past `limit`, [a, ..., h, ...] (n ids)."""
    if len(values) <= limit:
        return "[" + ", ".join(map(str, values)) + "]"
    return "[" + ", ".join(map(str, values[:limit])) + f", ...] ({len(values)} ids)"


def load_vocabulary(path) -> Vocabulary:
    path = Path(path)
    if not path.is_file():
        raise VocabError(f"vocabulary {path}: expected a vocabulary file (rtvla-edge vocab build), found "
                         f"{'a directory' if path.is_dir() else 'nothing'}")
    label = f"vocabulary {path}"
    data = read_json(path, MAX_VOCAB_BYTES, label=label, kind="a vocabulary", error=VocabError)
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("format_version") != FORMAT_VERSION:
        found = {k: data.get(k) for k in ("format", "format_version")} if isinstance(data, dict) else type(data).__name__
        raise VocabError(f"vocabulary {path}: expected format {FORMAT!r} version {FORMAT_VERSION}, found {found!r}")
    check(data, SCHEMA, label=label, error=VocabError)
    ids, tokenizer = data["ids"], data["tokenizer"]
    vocab = Vocabulary(tuple(ids), tokenizer["sha256"], tokenizer["size"], data.get("kept", {}),
                       data.get("source", {}), data.get("coverage"), str(path))
    if vocab.sha256 != data["ids_sha256"]:
        raise VocabError(f"vocabulary {path}: ids_sha256 {str(data['ids_sha256'])[:16]} does not match its ids "
                         f"({vocab.sha256[:16]}): the file was edited or damaged")
    return vocab


def bundle_vocabulary(root: Path, language: dict) -> Vocabulary | None:
    """The vocabulary a verified bundle ships, or None for a full-vocabulary bundle."""
    entry = language.get("vocab")
    if entry is None:
        return None
    root = Path(root)
    contained(root, entry["file"], subject=f"bundle {root}: language.vocab.file {entry['file']!r}",
              folder="the bundle directory", error=VocabError)
    vocab = load_vocabulary(root / entry["file"])
    if vocab.sha256 != entry["ids_sha256"]:
        raise VocabError(f"vocabulary {vocab.where}: ids_sha256 {vocab.sha256[:16]} is not the manifest's "
                         f"{entry['ids_sha256'][:16]}")
    return vocab
