"""A GGUF file's header walked and bounded before the `gguf` package reads it.

The gguf reader trusts its counts: a tensor count of 2^40, a string length beyond the file or a
7-dimensional tensor ends in numpy's words ("When changing to a larger dtype, its size must be a
divisor...", "index 0 is out of bounds"), or in a loop over 2^40 entries. This walk reads the same
layout with `struct`, refusing the first field out of bounds by name, the bound and what was found:

    "GGUF" | version u32 (2, 3) | tensor_count u64 | kv_count u64
    kv_count x   key (u64 length + UTF-8) | value type u32 | value (arrays: type u32, count u64, items)
    tensor_count x   name | n_dims u32 | dims u64 x n_dims | ggml type u32 | offset u64
    padding to general.alignment (default 32) | tensor data

Every length and count is bounded by the bytes left in the file, so the walk is linear in the
file's header, and every tensor's bytes must lie inside its data.
"""

from __future__ import annotations

import math
import mmap
import struct
from pathlib import Path

from rtvla_edge.core.errors import SourceFormatError
from rtvla_edge.core.untrusted import open_regular

VERSIONS = (2, 3)  # version 1 used 32-bit counts; the gguf package reads 2 and 3
MAX_TENSORS = 1 << 16  # Llama-3.1-405B has 1,138 tensors; a mixture of experts a few thousand
MAX_KV = 1 << 16  # metadata keys: SmolLM2's file has 37
MAX_KEY_BYTES = 1 << 16
MAX_DIMS = 4  # GGML_MAX_DIMS
MAX_ARRAY_NESTING = 4  # arrays of arrays: the format allows them, no model needs more than one level
# GGUF value types: struct format of the fixed-size ones; 8 = string, 9 = array.
SCALARS = {0: "B", 1: "b", 2: "H", 3: "h", 4: "I", 5: "i", 6: "f", 7: "?", 10: "Q", 11: "q", 12: "d"}
STRING, ARRAY = 8, 9


class _Walk:
    def __init__(self, path: Path, data):
        self.path, self.data, self.at = path, data, 0

    def refuse(self, message: str):
        raise SourceFormatError(f"GGUF {self.path}: {message}")

    def left(self) -> int:
        return len(self.data) - self.at

    def take(self, fmt: str, what: str):
        size = struct.calcsize("<" + fmt)
        if size > self.left():
            self.refuse(f"{what} at byte {self.at:,} needs {size} bytes, the file ends {self.left():,} bytes later")
        value = struct.unpack_from("<" + fmt, self.data, self.at)
        self.at += size
        return value[0] if len(value) == 1 else value

    def count(self, what: str, bound: int, item_bytes: int) -> int:
        """A u64 count of items of at least `item_bytes` each: within `bound` and the bytes left."""
        n = self.take("Q", what)
        most = min(bound, self.left() // item_bytes)
        if n > most:
            self.refuse(f"{what} is {n:,}, expected at most {most:,} (the bound {bound:,}, or what the "
                        f"{self.left():,} bytes left can hold at {item_bytes} bytes each)")
        return n

    def string(self, what: str, bound: int | None = None) -> str:
        n = self.count(f"{what} length", self.left() if bound is None else bound, 1)
        raw = bytes(self.data[self.at:self.at + n])
        self.at += n
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            self.refuse(f"{what} is not UTF-8 ({raw[:40]!r})")

    def value(self, kind: int, what: str, nesting: int = 0) -> object:
        if kind in SCALARS:
            return self.take(SCALARS[kind], what)
        if kind == STRING:
            return self.string(what)
        if kind != ARRAY:
            self.refuse(f"{what} has value type {kind}, expected one of 0-12")
        if nesting >= MAX_ARRAY_NESTING:
            self.refuse(f"{what} nests arrays more than {MAX_ARRAY_NESTING} deep")
        item = self.take("I", f"{what} item type")
        smallest = struct.calcsize("<" + SCALARS[item]) if item in SCALARS else 8  # a string: its u64 length
        n = self.count(f"{what} item count", self.left(), smallest)
        if item in SCALARS:  # numbers are skipped whole, not unpacked one by one: a token list has 150k
            self.at += n * smallest
            return None
        for i in range(n):
            self.value(item, f"{what}[{i}]", nesting + 1)
        return None


def check_gguf_header(path: Path) -> None:
    """Raise SourceFormatError at the first header field of the GGUF file `path` out of bounds."""
    with open_regular(path, label=f"GGUF {path}", error=SourceFormatError) as f:
        if f.seek(0, 2) < 4:
            raise SourceFormatError(f"GGUF {path}: shorter than its 4-byte magic")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            _check(_Walk(path, data))


def _check(walk: _Walk) -> None:
    import gguf

    if walk.take("4s", "magic") != b"GGUF":
        walk.refuse("expected the magic b'GGUF'")
    version = walk.take("I", "header version")
    if version not in VERSIONS:
        walk.refuse(f"header version is {version}, expected one of {VERSIONS}")
    tensors = walk.count("header tensor_count", MAX_TENSORS, 8 + 4 + 4 + 8)  # name length, n_dims, type, offset
    keys = walk.count("header kv_count", MAX_KV, 8 + 4)  # key length, value type
    alignment = 32
    for k in range(keys):
        key = walk.string(f"metadata key #{k}", MAX_KEY_BYTES)
        value = walk.value(walk.take("I", f"metadata {key!r} value type"), f"metadata {key!r}")
        if key == "general.alignment":
            alignment = value
    if not isinstance(alignment, int) or alignment < 1 or alignment & (alignment - 1):
        walk.refuse(f"metadata 'general.alignment' is {alignment!r}, expected a power of two")
    infos = [_tensor_info(walk, t, gguf) for t in range(tensors)]
    data_start = -(-walk.at // alignment) * alignment
    data_bytes = len(walk.data) - data_start
    seen = set()
    for name, dims, kind, offset in infos:
        if name in seen:
            walk.refuse(f"tensor {name!r} appears twice")
        seen.add(name)
        block, type_bytes = gguf.GGML_QUANT_SIZES[gguf.GGMLQuantizationType(kind)]
        if dims[0] % block:
            walk.refuse(f"tensor {name!r}: its first dim {dims[0]} is not a multiple of the "
                        f"{gguf.GGMLQuantizationType(kind).name} block of {block}")
        size = math.prod(dims) // block * type_bytes
        if offset % alignment or offset + size > data_bytes:
            walk.refuse(f"tensor {name!r} ({gguf.GGMLQuantizationType(kind).name} {list(dims)}): {size:,} bytes at "
                        f"offset {offset:,}, expected an offset aligned to {alignment} with the bytes inside the "
                        f"{data_bytes:,} bytes of tensor data")


def _tensor_info(walk: _Walk, t: int, gguf) -> tuple[str, tuple[int, ...], int, int]:
    name = walk.string(f"tensor #{t} name", MAX_KEY_BYTES)
    n_dims = walk.take("I", f"tensor {name!r} n_dims")
    if not 1 <= n_dims <= MAX_DIMS:
        walk.refuse(f"tensor {name!r}: n_dims is {n_dims}, expected 1 to {MAX_DIMS}")
    dims = walk.take(f"{n_dims}Q", f"tensor {name!r} dims")
    dims = (dims,) if n_dims == 1 else tuple(dims)
    if min(dims) < 1:
        walk.refuse(f"tensor {name!r}: dims {list(dims)}, expected each >= 1")
    kind = walk.take("I", f"tensor {name!r} type")
    if kind not in {t.value for t in gguf.GGMLQuantizationType} or \
            gguf.GGMLQuantizationType(kind) not in gguf.GGML_QUANT_SIZES:
        walk.refuse(f"tensor {name!r}: ggml type {kind} is none the gguf package knows")
    return name, dims, kind, walk.take("Q", f"tensor {name!r} offset")
