"""A tokenizer.json (Hugging Face `tokenizers` format) and its identity.

The identity is a sha256 over the tokenizer's id -> token table (what an id means), not over the
file's bytes, so a re-serialised copy of the same tokenizer keeps it: a vocabulary records it, and
`vocab build`, `export --vocab` and `vocab coverage` refuse a tokenizer whose ids mean other tokens.
`tokenizers` is imported on first use: the runtime itself needs it only for text.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from rtvla_edge.core.errors import VocabError


@dataclass
class TokenizerInfo:
    """A loaded tokenizer and its identity: sha256 over its tokens in id order, and its size."""

    tokenizer: object  # tokenizers.Tokenizer
    path: str
    sha256: str
    size: int

    def encode_lines(self, lines: list[str]) -> list[list[int]]:
        return [e.ids for e in self.tokenizer.encode_batch(lines, add_special_tokens=False)]

    def special_ids(self) -> list[int]:
        return sorted(i for i, token in self.tokenizer.get_added_tokens_decoder().items() if token.special)

    def byte_ids(self) -> list[int]:
        """The base alphabet: single-character tokens that are not added tokens (256 for byte-level BPE)."""
        added = self.tokenizer.get_added_tokens_decoder()
        return sorted(i for token, i in self.tokenizer.get_vocab(with_added_tokens=False).items()
                      if len(token) == 1 and i not in added)

    def printable_ascii(self, token_id: int) -> bool:
        text = self.tokenizer.decode([token_id])
        return bool(text) and text.isascii() and text.isprintable()


def load_tokenizer(path) -> TokenizerInfo:
    """A Hugging Face tokenizer.json and its identity.

    The hash covers the id -> token table (what an id means), not the file's bytes, so a
    re-serialised copy of the same tokenizer keeps its hash.
    """
    path = Path(path)
    if not path.is_file():
        raise VocabError(f"tokenizer {path}: expected a Hugging Face tokenizer.json, found nothing")
    return _identify(lambda cls: cls.from_file(str(path)), str(path))


def tokenizer_from_json(text: str, where: str) -> TokenizerInfo:
    """The same for a tokenizer.json held as text (a checkpoint's own)."""
    return _identify(lambda cls: cls.from_str(text), where)


def _identify(load, where: str) -> TokenizerInfo:
    try:
        from tokenizers import Tokenizer
    except ModuleNotFoundError:
        raise VocabError("vocabularies need the `tokenizers` package (pip install tokenizers)") from None
    try:
        tokenizer = load(Tokenizer)
    except Exception as exc:  # tokenizers raises a bare Exception for unreadable files
        raise VocabError(f"tokenizer {where}: expected a Hugging Face tokenizer.json, could not load it ({exc})") from None
    size = tokenizer.get_vocab_size(with_added_tokens=True)
    table = "\n".join(str(tokenizer.id_to_token(i)) for i in range(size))
    return TokenizerInfo(tokenizer, where, hashlib.sha256(table.encode()).hexdigest(), size)
