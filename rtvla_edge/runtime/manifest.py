"""Read and verify a deployment bundle's `manifest.json` (torch-free).

A bundle is trusted only after `open_bundle` has checked, in this order: the schema version is one
this code knows; every file the manifest lists lies inside the bundle directory; every file's
sha256 matches; every ONNX graph's external-data locations are files the manifest lists. Nothing
is loaded into onnxruntime before that.
"""

from __future__ import annotations

import hashlib
import json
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


def _inside(root: Path, relative: str, what: str) -> Path:
    path = (root / relative).resolve()
    if not path.is_relative_to(root.resolve()):
        raise BundleIntegrityError(f"bundle {root}: {what} {relative!r} escapes the bundle directory")
    return path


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
    return manifest


def verify_files(root: Path, manifest: dict) -> None:
    """Every listed file inside the bundle and matching its sha256; external data listed too."""
    files = manifest.get("files", {})
    for relative, expected in files.items():
        path = _inside(root, relative, "file")
        if not path.is_file():
            raise BundleIntegrityError(f"bundle {root}: {relative} is listed in the manifest but missing")
        found = sha256_file(path)
        if found != expected:
            raise BundleIntegrityError(
                f"bundle {root}: {relative} was modified after export "
                f"(sha256 expected {expected[:16]}..., found {found[:16]}...)"
            )
    for graph in manifest.get("graphs", {}).values():
        if graph["file"] not in files:
            raise BundleIntegrityError(f"bundle {root}: graph file {graph['file']!r} has no sha256 in the manifest")
        for location in graph.get("external_data", []):
            _inside(root, location, "external-data location")
            if location not in files:
                raise BundleIntegrityError(
                    f"bundle {root}: external-data file {location!r} of {graph['file']} is not listed in the manifest"
                )


def verify_external_data_locations(root: Path, onnx_path: Path, allowed: set[str]) -> None:
    """Check the locations written inside an ONNX file itself (what onnxruntime would open).

    Reads only tensor metadata with the `onnx` package when available; the manifest check above
    already covers bundles whose graphs were not edited, and hashes forbid editing them.
    """
    try:
        import onnx
    except ModuleNotFoundError:  # a torch- and onnx-free vehicle image relies on the hashes
        return
    model = onnx.load(str(onnx_path), load_external_data=False)
    for tensor in _all_initializers(model.graph):
        for entry in tensor.external_data:
            if entry.key == "location":
                _inside(root, entry.value, "external-data location")
                if entry.value not in allowed:
                    raise BundleIntegrityError(
                        f"bundle {root}: {onnx_path.name} points at external data {entry.value!r}, "
                        f"which the manifest does not list"
                    )


def _all_initializers(graph):
    yield from graph.initializer
    for node in graph.node:
        for attr in node.attribute:
            if attr.g is not None and attr.g.node:
                yield from _all_initializers(attr.g)


def open_bundle(root: str | Path) -> Bundle:
    root = Path(root)
    if not root.is_dir():
        raise BundleError(f"bundle {root}: expected a bundle directory, found {'a file' if root.exists() else 'nothing'}")
    manifest = read_manifest(root)
    verify_files(root, manifest)
    graphs = {}
    for name, graph in manifest["graphs"].items():
        graphs[name] = GraphInfo(
            name=name,
            file=graph["file"],
            inputs=tuple(TensorInfo.from_json(t) for t in graph["inputs"]),
            outputs=tuple(TensorInfo.from_json(t) for t in graph["outputs"]),
        )
        verify_external_data_locations(root, root / graph["file"], set(graph.get("external_data", [])))
    return Bundle(root=root, manifest=manifest, graphs=graphs)
