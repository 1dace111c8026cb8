"""Reading tensors from the files published weights come in, with no code run: safetensors with the
`safetensors` package, torch files only through the checkpoint contract (weights_only)."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from rtvla_edge.core.errors import MissingShardError, SourceFormatError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.interchange.source import require

INDEX_NAME = "model.safetensors.index.json"
TORCH_SUFFIXES = (".pth", ".pt", ".bin")


@dataclass
class TensorSet:
    tensors: dict = field(default_factory=dict)  # source key -> tensor, as stored (dtype kept)
    tensor_files: dict[str, str] = field(default_factory=dict)  # source key -> file name
    files: dict[str, str] = field(default_factory=dict)  # file name -> sha256

    @property
    def stored_as(self) -> dict[str, int]:
        return dict(Counter(str(t.dtype).removeprefix("torch.") for t in self.tensors.values()))


def read_weights_file(path: Path) -> TensorSet:
    """One .safetensors or torch (.pth/.pt/.bin) file."""
    out = TensorSet()
    if path.suffix == ".safetensors":
        _add_safetensors(out, path, path.name)
    elif path.suffix in TORCH_SUFFIXES:
        from rtvla_edge.models.torch_files import read_tensors

        for key, tensor in read_tensors(path).items():
            out.tensors[key], out.tensor_files[key] = tensor, path.name
        out.files[path.name] = sha256_file(path)
    else:
        raise SourceFormatError(f"{path}: expected a .safetensors, .pth, .pt or .bin weights file")
    return out


def read_hf_folder(folder: Path) -> TensorSet:
    """A Hugging Face folder's weights: model.safetensors, or the shards its index names."""
    out = TensorSet()
    index = folder / INDEX_NAME
    if index.is_file():
        try:
            weight_map = json.loads(index.read_text())["weight_map"]
        except (ValueError, KeyError, TypeError) as exc:
            raise SourceFormatError(f"{index}: expected a safetensors index with a 'weight_map' ({exc})") from None
        by_shard: dict[str, list[str]] = {}
        for key, shard in weight_map.items():
            by_shard.setdefault(shard, []).append(key)
        for shard, keys in sorted(by_shard.items()):
            if not (folder / shard).is_file():
                raise MissingShardError(f"{index} names shard {shard}, which is not in {folder}; it holds "
                                        f"{len(keys)} tensor(s), e.g. {sorted(keys)[0]}")
            _add_safetensors(out, folder / shard, shard, expected=set(keys))
        out.files[INDEX_NAME] = sha256_file(index)
        return out
    single = folder / "model.safetensors"
    if single.is_file():
        _add_safetensors(out, single, single.name)
        return out
    found = sorted(p.name for p in folder.iterdir())
    raise SourceFormatError(f"{folder}: expected model.safetensors or {INDEX_NAME} beside config.json, found "
                            f"{found[:10]}")


def _add_safetensors(out: TensorSet, path: Path, name: str, expected: set[str] | None = None) -> None:
    require("safetensors", "safetensors")
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            keys = list(f.keys())
            missing = sorted((expected or set()) - set(keys))
            if missing:
                raise MissingShardError(f"{path}: the index promises {len(missing)} tensor(s) this shard lacks, "
                                        f"e.g. {missing[:3]}")
            for key in keys:
                out.tensors[key] = f.get_tensor(key)
                out.tensor_files[key] = name
    except SafetensorError as exc:
        raise SourceFormatError(f"{path}: not a readable safetensors file ({exc})") from None
    out.files[name] = sha256_file(path)
