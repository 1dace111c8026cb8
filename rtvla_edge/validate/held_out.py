"""The held-out text the language gates are measured on: `--text FILE`, or the shipped default.

The default (`rtvla_edge/texts/held-out.txt`) is the project's own writing, a few paragraphs of
driving explanations: no model here was trained on it, and it reads like the commentary a student
produces. A user's file is any UTF-8 text; it is tokenized by the tokenizer of the model judged
(the bundle's, or a trained judge's own), and the positions measured are its tokens, every one of
them up to what the decoder's KV cache holds (`language.max_positions`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from rtvla_edge.core.errors import HeldOutTextError
from rtvla_edge.core.untrusted import decode_text, read_bounded

DEFAULT_TEXT = "texts/held-out.txt"
MAX_TEXT_BYTES = 4 << 20  # 4 MiB: far more text than a decoder's context holds; a larger file is not text to judge on
MIN_TOKENS = 2  # one next-token prediction needs a token before it


@dataclass(frozen=True)
class HeldOutText:
    text: str
    source: str  # the file's path, or "the shipped default (texts/held-out.txt)"
    sha256: str  # of the UTF-8 bytes: caches of measured figures key on it

    def describe(self) -> dict:
        return {"source": self.source, "sha256": self.sha256, "characters": len(self.text)}

    def token_ids(self, encode, room: int, what: str) -> list[int]:
        """The text's ids by `encode(str) -> list[int]`, cut to `room` positions (the decoder's KV room)."""
        ids = list(encode(self.text))[:max(room, 0)]
        if len(ids) < MIN_TOKENS:
            raise HeldOutTextError(f"held-out text {self.source}: expected at least {MIN_TOKENS} tokens for {what}, "
                             f"found {len(ids)}")
        return ids


def held_out_text(path: str | Path | None = None) -> HeldOutText:
    """The text of `path` (UTF-8, read through the one bounded reader), or the shipped default when None."""
    if path is None:
        data = (resources.files("rtvla_edge") / DEFAULT_TEXT).read_bytes()  # package data, not a file handed in
        source = f"the shipped default ({DEFAULT_TEXT})"
    else:
        source = str(path)
        data = read_bounded(path, MAX_TEXT_BYTES, label=f"--text {source}", error=HeldOutTextError,
                            kind="held-out text")
    text = decode_text(data, label=f"--text {source}", error=HeldOutTextError)
    if not text.strip():
        raise HeldOutTextError(f"--text {source}: expected text, found "
                               f"{'an empty file' if not text else 'only whitespace'}")
    return HeldOutText(text, source, hashlib.sha256(data).hexdigest())
