"""Binding manifest.json to the hashed graphs, so that no field the runtime acts on is unverified.

The manifest lists every file's sha256, but it cannot list its own. Export therefore writes a digest
of the manifest into every graph's ONNX `metadata_props` (key `BINDING_KEY`) before the graphs are
hashed; `open_bundle` recomputes the digest from the manifest it read and compares:

    manifest.json --digest (all but `files`, `parity`)--> compared with the value in each graph
    each graph (holding the digest) --sha256--> compared with manifest.files

To change a field (the crop fraction, the camera, an output shape, the prompt ids) without being
caught, one must change the digest inside a graph, which changes that graph's sha256, which must then
be rewritten in `files`; that is a consistent forgery of the whole bundle, which hashes alone cannot
stop and a signature (`runtime.signature`) does.

Left out of the digest, and why:
- `files`: the graphs' own hashes, which depend on the digest written into them. Each entry is
  checked against the file it names, so an edit there is caught by the hash check instead.
- `parity`: the summary of parity.json, written after the graphs were bound and hashed (parity runs
  on the bound graphs). The runtime never acts on it; parity.json itself is hashed.

Canonical form: JSON with sorted keys, no whitespace, ASCII escapes (`json.dumps(sort_keys=True,
separators=(",", ":"), ensure_ascii=True)`). Python's float repr round-trips, so re-serialising the
parsed manifest gives the bytes export hashed; another implementation must keep shortest-repr floats.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from rtvla_edge.core.errors import BundleError, BundleIntegrityError
from rtvla_edge.runtime.onnx_wire import append_metadata_prop, metadata_props

BINDING_KEY = "rtvla_edge.manifest_sha256"
UNBOUND_FIELDS = ("files", "parity")


def manifest_digest(manifest: dict) -> str:
    content = {key: value for key, value in manifest.items() if key not in UNBOUND_FIELDS}
    try:
        text = json.dumps(content, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    except (ValueError, TypeError, RecursionError) as exc:
        raise BundleError(f"manifest: cannot be written in canonical JSON ({type(exc).__name__}: {exc})") from None
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def bind_graphs(root: Path, manifest: dict) -> str:
    """Write the manifest's digest into every graph it lists (export, before the files are hashed)."""
    digest = manifest_digest(manifest)
    for graph in manifest["graphs"].values():
        append_metadata_prop(root / graph["file"], BINDING_KEY, digest)
    return digest


def verify_binding(root: Path, manifest: dict) -> None:
    """Every graph carries exactly one digest, the digest of this manifest."""
    expected = manifest_digest(manifest)
    for name, graph in manifest["graphs"].items():
        found = [value for key, value in metadata_props(root / graph["file"]) if key == BINDING_KEY]
        if len(found) != 1:
            raise BundleIntegrityError(
                f"bundle {root}: graph {graph['file']} carries {len(found)} manifest digests ({BINDING_KEY}), "
                f"expected exactly 1: not a bundle exported by this rtvla-edge, or its graph was rewritten")
        if found[0] != expected:
            raise BundleIntegrityError(
                f"bundle {root}: manifest.json was modified after export: its digest {expected[:16]}... "
                f"differs from the {found[0][:16]}... that graph {name!r} ({graph['file']}) was exported with")
