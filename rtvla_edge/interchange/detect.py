"""Which format a source is, from its contents (never from its name alone)."""

from __future__ import annotations

from pathlib import Path

from rtvla_edge.core.errors import SourceFormatError
from rtvla_edge.interchange.source import Source

_GGUF_MAGIC = b"GGUF"


def open_source(path: Path) -> Source:
    if not path.exists():
        raise SourceFormatError(f"{path}: no such file or folder")
    if path.is_dir():
        if (path / "config.json").is_file():
            from rtvla_edge.interchange.hf_import import hf_source

            return hf_source(path)
        raise SourceFormatError(f"{path}: a folder without config.json; expected a Hugging Face model folder")
    with path.open("rb") as f:
        head = f.read(4)
    if head == _GGUF_MAGIC:
        from rtvla_edge.interchange.gguf_import import gguf_source

        return gguf_source(path)
    if path.suffix in (".safetensors", ".pth", ".pt", ".bin"):
        from rtvla_edge.interchange.file_import import weights_file_source

        return weights_file_source(path)
    raise SourceFormatError(
        f"{path}: not a format import reads; expected a GGUF file, a Hugging Face folder (config.json + "
        f"*.safetensors), a timm EVA-02 file or SimLingo's pytorch_model.pt")
