"""Read and verify a deployment bundle's `manifest.json` (torch-free, onnx-free).

A bundle is trusted only after `open_bundle` has checked, in this order: when trusted keys are
given, the Ed25519 signature over manifest.json (`runtime.signature`); the manifest is JSON of a
format and schema version this code knows, and every field the runtime reads has the type and range
it needs (`runtime.schema`); every path the manifest names lies inside the bundle directory; every
listed file's sha256 matches; every external-data location written inside each ONNX graph lies
inside the bundle and is a file the manifest lists; every graph carries the digest of this very
manifest (`runtime.binding`), so no field of it was edited after export. Nothing is loaded into
onnxruntime before that.

Why read the ONNX files ourselves: whoever can edit a graph of an unsigned bundle can rewrite its
hash too. Hashes catch corruption and accidental edits; they cannot stop a graph that names
`../../somewhere` as its external data. onnxruntime 1.32 refuses such a graph on its own
(absolute locations, `..` escapes and symlinks out of the model directory all fail session
creation with a generic `Fail`), but older releases did not, and a vehicle image may pin one. So
the locations are read from the protobuf here (`runtime.onnx_wire`), without the `onnx` package,
which a vehicle image does not carry.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rtvla_edge.core.errors import (
    BundleError,
    BundleIntegrityError,
    ManifestSchemaError,
)
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.core.untrusted import contained, parse_json, read_bounded
from rtvla_edge.runtime.binding import verify_binding
from rtvla_edge.runtime.onnx_wire import external_data_locations
from rtvla_edge.runtime.schema import check_manifest

BUNDLE_FORMAT = "rtvla-edge/bundle"
# 2: manifests bound to their graphs (runtime.binding) and language.max_positions.
SCHEMA_VERSION = 2
MANIFEST_NAME = "manifest.json"
# A manifest is a few hundred kB even for the true-size teacher; a larger one is not ours.
MAX_MANIFEST_BYTES = 16 << 20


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
    manifest_bytes: bytes = b""  # exactly what was read and verified: what a signature covers
    signed_by: str | None = None  # the trusted key's id when opened with trusted_keys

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


def open_bundle(root: str | Path, trusted_keys=None) -> Bundle:
    """Verify and open the bundle at `root`; with `trusted_keys` (public keys, see
    runtime.signature) it must also carry a signature by one of them."""
    root = Path(root)
    if not root.is_dir():
        found = "a file" if root.exists() else "nothing"
        raise BundleError(f"bundle {root}: expected a bundle directory, found {found}")
    raw = read_manifest_bytes(root)
    signed_by = None
    if trusted_keys is not None:
        from rtvla_edge.runtime.signature import (
            verify_signature,  # needs `cryptography`: only here
        )

        signed_by = verify_signature(root, raw, trusted_keys)
    manifest = parse_manifest(root, raw)
    graphs = parse_graphs(root, manifest)
    verify_files(root, manifest)
    for name, graph in graphs.items():
        allowed = set(manifest["graphs"][name].get("external_data", []))
        verify_external_data_locations(root, root / graph.file, allowed)
    verify_binding(root, manifest)
    return Bundle(root=root, manifest=manifest, graphs=graphs, manifest_bytes=raw, signed_by=signed_by)


def as_bundle(bundle: "str | Path | Bundle", trusted_keys=None) -> Bundle:
    """A runner's bundle argument: a directory (opened and verified here) or an opened Bundle (its
    signature re-checked against `trusted_keys` when they are given)."""
    if isinstance(bundle, Bundle):
        if trusted_keys is not None:
            from rtvla_edge.runtime.signature import verify_signature

            signed_by = verify_signature(bundle.root, bundle.manifest_bytes, trusted_keys)
            return Bundle(bundle.root, bundle.manifest, bundle.graphs, bundle.manifest_bytes, signed_by)
        return bundle
    if not isinstance(bundle, (str, Path)) and not hasattr(bundle, "__fspath__"):
        raise BundleError(f"bundle: expected a bundle directory or an opened Bundle, found {type(bundle).__name__}")
    return open_bundle(bundle, trusted_keys)


def read_manifest_bytes(root: Path) -> bytes:
    manifest_path = root / MANIFEST_NAME
    if not manifest_path.is_file():
        raise BundleError(f"bundle {root}: expected a {MANIFEST_NAME}, found none (is this an exported bundle?)")
    return read_bounded(manifest_path, MAX_MANIFEST_BYTES, label=f"bundle {root}: {MANIFEST_NAME}",
                        error=ManifestSchemaError, kind="a manifest")


def read_manifest(root: Path) -> dict:
    return parse_manifest(root, read_manifest_bytes(root))


def parse_manifest(root: Path, raw: bytes) -> dict:
    """The manifest's JSON, of our format and schema version, every field the runtime reads checked."""
    manifest = parse_json(raw, label=f"bundle {root}: {MANIFEST_NAME}", kind="a manifest", error=ManifestSchemaError)
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise BundleError(f"bundle {root}: expected format {BUNDLE_FORMAT!r}, found {found!r}")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise BundleError(
            f"bundle {root}: manifest schema version {version!r} is not one this rtvla-edge reads "
            f"(expected {SCHEMA_VERSION}); re-export the bundle or upgrade rtvla-edge"
        )
    check_manifest(root, manifest)
    return manifest


def is_bundle_dir(path: Path) -> bool:
    """Whether `path` holds a manifest of ours (format tag), whatever its version or state: the test
    for a directory that `export --force` may replace."""
    data = peek_manifest(path)
    return isinstance(data, dict) and data.get("format") == BUNDLE_FORMAT


def peek_manifest(path: Path) -> object:
    """The JSON in `path`'s manifest.json, unchecked, or None when there is none within the manifest's
    size and nesting bounds: for a glance (is this a bundle, of which version), never for opening one."""
    label = f"{path}: {MANIFEST_NAME}"
    try:
        raw = read_bounded(path / MANIFEST_NAME, MAX_MANIFEST_BYTES, label=label, error=ManifestSchemaError)
        return parse_json(raw, label=label, kind="a manifest", error=ManifestSchemaError)
    except ManifestSchemaError:
        return None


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
    return contained(root, relative, subject=f"bundle {root}: {what} {relative!r}", folder="the bundle directory",
                     error=BundleIntegrityError)


def verify_external_data_locations(root: Path, onnx_path: Path, allowed: set[str]) -> None:
    """Check the locations written inside an ONNX file itself (what onnxruntime would open).

    onnxruntime resolves a location against the graph file's directory; `allowed` holds the
    manifest's bundle-relative names for this graph's external data.
    """
    bundle = root.resolve()
    for tensor, location in external_data_locations(onnx_path):
        where = f"bundle {root}: external data {location!r} of tensor {tensor!r} in {onnx_path.name}"
        path = contained(root, location, subject=where, folder="the bundle directory", error=BundleIntegrityError,
                         base=onnx_path.parent)
        if path.relative_to(bundle).as_posix() not in allowed:
            raise BundleIntegrityError(f"{where} is not a file the manifest lists for this graph")
