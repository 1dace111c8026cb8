"""Reading tensors from the files published weights come in, with no code run: safetensors with the
`safetensors` package, torch files only through the checkpoint contract (weights_only)."""

from __future__ import annotations

import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from rtvla_edge.core.errors import MissingShardError, SourceFormatError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.core.schema import Int, List, Map, Object, String, check
from rtvla_edge.core.untrusted import contained, open_regular, parse_json, read_json
from rtvla_edge.interchange.source import require

INDEX_NAME = "model.safetensors.index.json"
TORCH_SUFFIXES = (".pth", ".pt", ".bin")
# An index names each tensor's shard: ~100 kB for Llama-3.1-405B's 1,138 tensors.
MAX_INDEX_BYTES = 16 << 20
INDEX = Object({"weight_map": Map(String())}, {"metadata": Object({}, extra=True)}, extra=True)
# The safetensors format: an 8-byte little-endian header length, that many bytes of JSON, the data.
# 100,000,000 bytes is the format's own header limit (the `safetensors` crate's MAX_HEADER_SIZE).
MAX_HEADER_BYTES = 100_000_000
DTYPE_BYTES = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
               "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8}
TENSOR_ENTRY = Object({"dtype": String(choices=tuple(DTYPE_BYTES)), "shape": List(Int(0), max_length=8),
                       "data_offsets": List(Int(0), length=2)})
HEADER = Object({}, {"__metadata__": Map(String(allow_empty=True))}, extra=TENSOR_ENTRY)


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
        weight_map = read_json(index, MAX_INDEX_BYTES, label=str(index), kind="a safetensors index",
                               error=SourceFormatError, schema=INDEX)["weight_map"]
        by_shard: dict[str, list[str]] = {}
        for key, shard in weight_map.items():
            by_shard.setdefault(shard, []).append(key)
        for shard, keys in sorted(by_shard.items()):
            contained(folder, shard, subject=f"{index}: shard {shard!r}", folder=f"the model folder {folder}",
                      error=SourceFormatError)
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

    check_safetensors_header(path)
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


def check_safetensors_header(path: Path) -> None:
    """The header of a .safetensors file, checked in the project's words before `safetensors` reads it:
    its length within the file and the format's limit, JSON of known dtypes and shapes, and each
    tensor's bytes exactly its shape's, inside the data."""
    label = str(path)
    with open_regular(path, label=label, error=SourceFormatError) as f:
        size = os.fstat(f.fileno()).st_size
        prefix = f.read(8)
        if len(prefix) < 8:
            raise SourceFormatError(f"{label}: {size} bytes, shorter than a safetensors header length (8 bytes)")
        length = int.from_bytes(prefix, "little")
        if not 2 <= length <= min(MAX_HEADER_BYTES, size - 8):
            raise SourceFormatError(f"{label}: header length {length:,}: expected 2 to "
                                    f"{min(MAX_HEADER_BYTES, max(size - 8, 2)):,} bytes (the file holds {size:,})")
        header = parse_json(f.read(length), label=f"{label} header", kind="a safetensors header",
                            error=SourceFormatError)
    check(header, HEADER, label=f"{label} header", error=SourceFormatError)
    data_bytes = size - 8 - length
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        begin, end = entry["data_offsets"]
        expected = math.prod(entry["shape"]) * DTYPE_BYTES[entry["dtype"]]
        if not begin <= end <= data_bytes or end - begin != expected:
            raise SourceFormatError(
                f"{label}: tensor {name!r} ({entry['dtype']} {entry['shape']}) spans bytes [{begin:,}, {end:,}) of "
                f"the data; expected {expected:,} bytes within its {data_bytes:,}", name)
