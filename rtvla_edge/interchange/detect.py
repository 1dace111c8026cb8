"""Which format a source is, from its contents (never from its name alone)."""

from __future__ import annotations

from pathlib import Path

from rtvla_edge.errors import SourceFormatError
from rtvla_edge.interchange.source import Source

_GGUF_MAGIC = b"GGUF"


def open_source(path: Path) -> Source:
    if not path.exists():
        raise SourceFormatError(f"{path}: no such file or folder")
    if path.is_file():
        with path.open("rb") as f:
            head = f.read(4)
        if head == _GGUF_MAGIC:
            from rtvla_edge.interchange.gguf_import import gguf_source

            return gguf_source(path)
    raise SourceFormatError(
        f"{path}: not a format import reads; expected a GGUF file, a Hugging Face folder (config.json + "
        f"*.safetensors), a timm EVA-02 file or SimLingo's pytorch_model.pt")
