"""What every source reader hands the importer: the tensors' mapping onto our model, the source's
own statement of its architecture, its files' hashes and its tokenizer."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from rtvla_edge.core.config import DecoderConfig, ModelConfig
from rtvla_edge.interchange.targets import SourceField
from rtvla_edge.models.keymap import KeyMapping


@dataclass
class Source:
    format: str  # e.g. "gguf", "hf-qwen2": recorded in the checkpoint's provenance
    description: str  # printed: what was detected
    path: Path
    kind: str  # the model kind it fills: "student" or "teacher"
    part: str  # the part it fills by default (PARTS in importer)
    parts: tuple[str, ...]  # the parts it can fill
    tensor_count: int
    tensor_files: dict[str, str]  # source key -> the file that holds it (shards differ)
    # (target config, part) -> {our part: mapping whose keys are full-model keys}
    map: Callable[[ModelConfig, str], dict[str, KeyMapping]]
    files: dict[str, str] = field(default_factory=dict)  # file name -> sha256
    decoder: DecoderConfig | None = None  # the decoder the source describes, when it holds one
    decoder_fields: list[SourceField] = field(default_factory=list)
    tokenizer_json: str | None = None
    stored_as: dict[str, int] = field(default_factory=dict)  # source dtype / GGML type -> tensor count
    notes: list[str] = field(default_factory=list)  # refusals and conversions worth printing


def require(module: str, package: str):
    """Import an optional dependency of `import`, or say which extra provides it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ModuleNotFoundError:
        from rtvla_edge.core.errors import WeightsImportError

        raise WeightsImportError(f"import needs the `{package}` package for this source: "
                                 f"pip install 'rtvla-edge[interchange]'") from None


