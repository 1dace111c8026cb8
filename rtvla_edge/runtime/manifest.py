"""Read and verify a deployment bundle's `manifest.json` (torch-free, onnx-free).

A bundle is trusted only after `open_bundle` has checked, in this order: the manifest exists and is
of a schema version this code knows; every path the manifest names lies inside the bundle
directory; every listed file's sha256 matches; every external-data location written inside each
ONNX graph lies inside the bundle and is a file the manifest lists. Nothing is loaded into
onnxruntime before that.

Why read the ONNX files ourselves: the manifest is not signed, so whoever can edit a graph can
rewrite its hash too. Hashes catch corruption and accidental edits; they cannot stop a graph that
names `../../somewhere` as its external data. onnxruntime 1.32 refuses such a graph on its own
(absolute locations, `..` escapes and symlinks out of the model directory all fail session
creation with a generic `Fail`), but older releases did not, and a vehicle image may pin one. So
the locations are read from the protobuf here, with a few lines of wire-format parsing instead of
the `onnx` package, which a vehicle image does not carry.
"""

from __future__ import annotations

import hashlib
import json
import mmap
from dataclasses import dataclass
from pathlib import Path

from rtvla_edge.errors import BundleError, BundleIntegrityError

BUNDLE_FORMAT = "rtvla-edge/bundle"
SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class TensorInfo:
    name: str
    dtype: str  # numpy dtype name: "float32", "int64", "uint8"
    shape: tuple  # ints for fixed dims, strings for symbolic ones
    unit: str = ""
    frame: str = ""
    description: str = ""

    @classmethod
    def from_json(cls, data: dict) -> "TensorInfo":
        return cls(data["name"], data["dtype"], tuple(data["shape"]), data.get("unit", ""),
                   data.get("frame", ""), data.get("description", ""))


@dataclass(frozen=True)
class GraphInfo:
    name: str
    file: str
    inputs: tuple[TensorInfo, ...]
    outputs: tuple[TensorInfo, ...]

    def input(self, name: str) -> TensorInfo:
        return next(t for t in self.inputs if t.name == name)

    def output(self, name: str) -> TensorInfo:
        return next(t for t in self.outputs if t.name == name)


@dataclass(frozen=True)
class Bundle:
    """A verified bundle: its directory and parsed manifest."""

    root: Path
    manifest: dict
    graphs: dict[str, GraphInfo]

    def path(self, name: str) -> Path:
        return self.root / self.graphs[name].file

    @property
    def config(self) -> dict:
        return self.manifest["model"]["config"]

    @property
    def language(self) -> dict:
        return self.manifest["language"]

    @property
    def tokenizer_path(self) -> Path | None:
        name = self.manifest.get("tokenizer")
        return self.root / name if name else None


def open_bundle(root: str | Path) -> Bundle:
    root = Path(root)
    if not root.is_dir():
        found = "a file" if root.exists() else "nothing"
        raise BundleError(f"bundle {root}: expected a bundle directory, found {found}")
    manifest = read_manifest(root)
    graphs = parse_graphs(root, manifest)
    verify_files(root, manifest)
    for name, graph in graphs.items():
        allowed = set(manifest["graphs"][name].get("external_data", []))
        verify_external_data_locations(root, root / graph.file, allowed)
    return Bundle(root=root, manifest=manifest, graphs=graphs)


def read_manifest(root: Path) -> dict:
    manifest_path = root / MANIFEST_NAME
    if not manifest_path.is_file():
        raise BundleError(f"bundle {root}: expected a {MANIFEST_NAME}, found none (is this an exported bundle?)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"bundle {root}: {MANIFEST_NAME} is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise BundleError(f"bundle {root}: expected format {BUNDLE_FORMAT!r}, found {found!r}")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise BundleError(
            f"bundle {root}: manifest schema version {version!r} is not one this rtvla-edge reads "
            f"(expected {SCHEMA_VERSION}); re-export the bundle or upgrade rtvla-edge"
        )
    files = manifest.get("files")
    if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        raise BundleError(f"bundle {root}: manifest 'files' must map relative paths to sha256 strings")
    if not isinstance(manifest.get("graphs"), dict) or not manifest["graphs"]:
        raise BundleError(f"bundle {root}: manifest lists no graphs")
    return manifest


def parse_graphs(root: Path, manifest: dict) -> dict[str, GraphInfo]:
    graphs = {}
    for name, graph in manifest["graphs"].items():
        try:
            graphs[name] = GraphInfo(
                name=name,
                file=graph["file"],
                inputs=tuple(TensorInfo.from_json(t) for t in graph["inputs"]),
                outputs=tuple(TensorInfo.from_json(t) for t in graph["outputs"]),
            )
        except (KeyError, TypeError) as exc:
            raise BundleError(f"bundle {root}: manifest graph {name!r} is malformed (missing or bad {exc})") from None
    return graphs


def verify_files(root: Path, manifest: dict) -> None:
    """Every path the manifest names inside the bundle; every listed file present and unmodified."""
    files = manifest["files"]
    for relative in files:
        inside(root, relative, "file")
    for graph in manifest["graphs"].values():
        inside(root, graph["file"], "graph file")
        if graph["file"] not in files:
            raise BundleIntegrityError(f"bundle {root}: graph file {graph['file']!r} has no sha256 in the manifest")
        for location in graph.get("external_data", []):
            inside(root, location, "external-data location")
            if location not in files:
                raise BundleIntegrityError(
                    f"bundle {root}: external-data file {location!r} of {graph['file']} is not listed in the manifest"
                )
    tokenizer = manifest.get("tokenizer")
    if tokenizer:
        inside(root, tokenizer, "tokenizer")
        if tokenizer not in files:
            raise BundleIntegrityError(f"bundle {root}: tokenizer {tokenizer!r} has no sha256 in the manifest")
    # Hashing last: a path check is instant, a hash reads hundreds of MB.
    for relative, expected in files.items():
        path = root / relative
        if not path.is_file():
            raise BundleIntegrityError(f"bundle {root}: {relative} is listed in the manifest but missing")
        found = sha256_file(path)
        if found != expected:
            raise BundleIntegrityError(
                f"bundle {root}: {relative} was modified after export "
                f"(sha256 expected {expected[:16]}..., found {found[:16]}...)"
            )


def inside(root: Path, relative: str, what: str) -> Path:
    """`root / relative`, resolved (symlinks followed); a BundleIntegrityError when it leaves `root`."""
    if Path(relative).is_absolute():
        raise BundleIntegrityError(
            f"bundle {root}: {what} {relative!r} is an absolute path; expected one inside the bundle")
    path = (root / relative).resolve()
    if not path.is_relative_to(root.resolve()):
        raise BundleIntegrityError(f"bundle {root}: {what} {relative!r} escapes the bundle directory")
    return path


def verify_external_data_locations(root: Path, onnx_path: Path, allowed: set[str]) -> None:
    """Check the locations written inside an ONNX file itself (what onnxruntime would open).

    onnxruntime resolves a location against the graph file's directory; `allowed` holds the
    manifest's bundle-relative names for this graph's external data.
    """
    bundle = root.resolve()
    for tensor, location in external_data_locations(onnx_path):
        where = f"bundle {root}: {onnx_path.name} tensor {tensor!r} names external data {location!r}"
        if Path(location).is_absolute():
            raise BundleIntegrityError(f"{where}, an absolute path; expected one inside the bundle")
        path = (onnx_path.parent / location).resolve()
        if not path.is_relative_to(bundle):
            raise BundleIntegrityError(f"{where}, which escapes the bundle directory")
        if path.relative_to(bundle).as_posix() not in allowed:
            raise BundleIntegrityError(f"{where}, which the manifest does not list for this graph")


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
