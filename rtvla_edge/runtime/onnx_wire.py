"""Just enough of ONNX's protobuf wire format to read what bundle verification needs, without the
`onnx` package (a vehicle image does not carry it): the external-data locations of every tensor, and
the model's `metadata_props`; and, for export, appending one `metadata_props` entry to a saved model.

Appending works because protobuf defines the concatenation of two serialised messages as their
merge, with repeated fields appended (protobuf encoding guide, "Last One Wins" / repeated fields):
a ModelProto file followed by one more field-14 record is that model with one more entry, and the
graph bytes, however large, are neither read nor rewritten.
"""

from __future__ import annotations

import mmap
from pathlib import Path

from rtvla_edge.core.errors import BundleError

# --- ONNX protobuf, just enough to find external-data locations -------------------------------
# Each message type -> {field number: message type of that field}, for the fields that can hold a
# TensorProto at any depth (subgraphs of If/Loop, function bodies, training graphs, sparse tensors).
# Numbers from onnx.proto; tests check them against the onnx package's own descriptors.
ONNX_MESSAGE_FIELDS = {
    "ModelProto": {7: "GraphProto", 20: "TrainingInfoProto", 25: "FunctionProto"},
    "TrainingInfoProto": {1: "GraphProto", 2: "GraphProto"},
    "FunctionProto": {7: "NodeProto", 11: "AttributeProto"},
    "GraphProto": {1: "NodeProto", 5: "TensorProto", 15: "SparseTensorProto"},
    "NodeProto": {5: "AttributeProto"},
    "AttributeProto": {5: "TensorProto", 6: "GraphProto", 10: "TensorProto", 11: "GraphProto",
                       22: "SparseTensorProto", 23: "SparseTensorProto"},
    "SparseTensorProto": {1: "TensorProto", 2: "TensorProto"},
}
TENSOR_NAME, TENSOR_EXTERNAL_DATA = 8, 13  # TensorProto.name, TensorProto.external_data
ENTRY_KEY, ENTRY_VALUE = 1, 2  # StringStringEntryProto


class _Malformed(Exception):
    pass


MODEL_METADATA_PROPS = 14  # ModelProto.metadata_props (StringStringEntryProto, repeated)


def external_data_locations(onnx_path: Path) -> list[tuple[str, str]]:
    """(tensor name, location) of every tensor in the file that names external data."""
    try:
        with open(onnx_path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            return _locations(buf)
    except (_Malformed, ValueError) as exc:  # mmap raises ValueError on an empty file
        raise BundleError(f"bundle graph {onnx_path}: not a readable ONNX model ({exc})") from None


def _locations(buf) -> list[tuple[str, str]]:
    found = []
    stack = [("ModelProto", 0, len(buf))]  # explicit stack: nesting depth is the file's to choose
    while stack:
        kind, start, end = stack.pop()
        if kind == "TensorProto":
            name, locations = "", []
            for number, begin, stop in _fields(buf, start, end):
                if number == TENSOR_NAME:
                    name = _text(buf, begin, stop)
                elif number == TENSOR_EXTERNAL_DATA:
                    entry = {n: _text(buf, b, s) for n, b, s in _fields(buf, begin, stop)}
                    if entry.get(ENTRY_KEY) == "location":
                        locations.append(entry.get(ENTRY_VALUE, ""))
            found += [(name, location) for location in locations]
            continue
        children = ONNX_MESSAGE_FIELDS[kind]
        stack += [(children[n], b, s) for n, b, s in _fields(buf, start, end) if n in children]
    return found


def _fields(buf, start: int, end: int):
    """(field number, start, end) of each length-delimited field of the message in buf[start:end];
    scalar fields are skipped (none of them can name a file)."""
    pos = start
    while pos < end:
        key, pos = _varint(buf, pos, end)
        number, wire_type = key >> 3, key & 7
        if wire_type == 0:
            _, pos = _varint(buf, pos, end)
        elif wire_type == 1:
            pos += 8
        elif wire_type == 5:
            pos += 4
        elif wire_type == 2:
            length, pos = _varint(buf, pos, end)
            if pos + length > end:
                raise _Malformed(f"field {number} runs past the end of its message at byte {pos}")
            yield number, pos, pos + length
            pos += length
        else:  # groups (3, 4) are not used by ONNX; 6, 7 do not exist
            raise _Malformed(f"unexpected protobuf wire type {wire_type} at byte {pos}")
    if pos != end:
        raise _Malformed(f"a field runs past the end of its message at byte {end}")


def _varint(buf, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while pos < end and shift < 64:
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7
    raise _Malformed(f"truncated or overlong varint before byte {pos}")


def _text(buf, start: int, end: int) -> str:
    try:
        return bytes(buf[start:end]).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _Malformed(f"a string field is not UTF-8 ({exc})") from None


def metadata_props(onnx_path: Path) -> list[tuple[str, str]]:
    """The model's metadata_props entries as (key, value), in file order (duplicates kept)."""
    try:
        with open(onnx_path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            entries = []
            for number, begin, stop in _fields(buf, 0, len(buf)):
                if number == MODEL_METADATA_PROPS:
                    entry = {n: _text(buf, b, s) for n, b, s in _fields(buf, begin, stop)}
                    entries.append((entry.get(ENTRY_KEY, ""), entry.get(ENTRY_VALUE, "")))
            return entries
    except (_Malformed, ValueError) as exc:
        raise BundleError(f"bundle graph {onnx_path}: not a readable ONNX model ({exc})") from None


def append_metadata_prop(onnx_path: Path, key: str, value: str) -> None:
    """Add one metadata_props entry to a saved model in place (module docstring: why appending works)."""
    entry = _length_delimited(ENTRY_KEY, key.encode()) + _length_delimited(ENTRY_VALUE, value.encode())
    with open(onnx_path, "ab") as f:
        f.write(_length_delimited(MODEL_METADATA_PROPS, entry))


def _length_delimited(number: int, payload: bytes) -> bytes:
    return _encode_varint(number << 3 | 2) + _encode_varint(len(payload)) + payload


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)
