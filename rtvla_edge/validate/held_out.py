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

from rtvla_edge.core.errors import InputError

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
            raise InputError(f"held-out text {self.source}: expected at least {MIN_TOKENS} tokens for {what}, "
                             f"found {len(ids)}")
        return ids


def held_out_text(path: str | Path | None = None) -> HeldOutText:
    """The text of `path` (UTF-8), or the shipped default when None."""
    if path is None:
        data = (resources.files("rtvla_edge") / DEFAULT_TEXT).read_bytes()
        source = f"the shipped default ({DEFAULT_TEXT})"
    else:
        path = Path(path)
        if not path.is_file():
            raise InputError(f"--text {path}: expected a UTF-8 text file, found "
                             f"{'a directory' if path.is_dir() else 'nothing'}")
        with path.open("rb") as f:
            data = f.read(MAX_TEXT_BYTES + 1)
        if len(data) > MAX_TEXT_BYTES:
            raise InputError(f"--text {path}: expected at most {MAX_TEXT_BYTES >> 20} MiB of text, found more")
        source = str(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"--text {source}: expected UTF-8 text ({exc})") from None
    if not text.strip():
        raise InputError(f"--text {source}: expected text, found {'an empty file' if not text else 'only whitespace'}")
    return HeldOutText(text, source, hashlib.sha256(data).hexdigest())
