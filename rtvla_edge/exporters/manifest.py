"""What an export writes beside its graphs: the manifest (design.md section 3) and each graph's
ONNX metadata_props, and how the manifest is written (every file hashed, atomically)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from rtvla_edge import __version__
from rtvla_edge.core.config import to_dict
from rtvla_edge.core.errors import ExportError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.exporters.vocabulary import manifest_entry
from rtvla_edge.runtime.binding import BINDING_KEY, UNBOUND_FIELDS
from rtvla_edge.runtime.manifest import BUNDLE_FORMAT, MANIFEST_NAME, SCHEMA_VERSION
from rtvla_edge.runtime.preprocess import describe as describe_preprocess

DEFAULT_OPSET = 18
# Opsets with which both model kinds export, pass onnx.checker and parity (tested in
# tests/test_export.py::test_every_offered_opset_exports; see OPSETS_FAILING for the others).
OPSETS = (18, 19, 20, 21, 22, 23)
PARITY_NAME = "parity.json"
TOKENIZER_NAME = "tokenizer.json"
# The most positions (latents or image embeddings, prompt, commentary) a generation may hold in its
# KV cache. The decoders' RoPE is computed from position ids, so this is a memory bound, not a
# table size: 4,096 positions are 25 MB of KV per sample for rtvla-small's decoder and 101 MB for
# SimLingo's Qwen2-0.5B, while a commentary is ~100 tokens after a prefix of 47 (rtvla-small) or
# ~560 (SimLingo) positions.
MAX_POSITIONS = 4096


def check_opset(opset: object) -> int:
    if isinstance(opset, bool) or opset not in OPSETS:
        raise ExportError(f"opset: expected one of {list(OPSETS)}, the opsets both model kinds export with, "
                          f"found {opset!r}")
    return int(opset)


def versions() -> dict[str, str]:
    import onnx
    import onnxruntime
    import onnxscript
    import torch

    return {"rtvla_edge": __version__, "torch": str(torch.__version__), "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "onnxscript": onnxscript.__version__}


def build_manifest(loaded, specs, opset: int, precision: str, tokenizer: str | None, vocab=None) -> dict:
    config = loaded.config
    manifest = {
        "format": BUNDLE_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "model": {
            "kind": config.kind,
            "profile": loaded.metadata.get("profile"),
            "trained": loaded.metadata.get("trained"),
            "checkpoint": {"file": Path(loaded.path).name, "sha256": sha256_file(Path(loaded.path)),
                           "format": loaded.source_format},
            "config": to_dict(config),
        },
        "precision": precision,
        "opset": opset,
        "versions": versions(),
        "preprocess": describe_preprocess(to_dict(config.preprocess)),
        "camera": to_dict(config.camera),
        "coordinate_frame": "ego: x forward, y right, metres; origin at the ego vehicle",
        "graphs": {spec.name: {**spec.to_json(), "precision": precision} for spec in specs},
        "language": {
            "prompt_ids": list(config.language.prompt_ids),
            "stop_ids": list(config.language.stop_ids),
            "max_new_tokens": config.language.max_new_tokens,
            "max_positions": MAX_POSITIONS,
        },
        "tokenizer": TOKENIZER_NAME if tokenizer else None,
        "binding": {"metadata_key": BINDING_KEY, "in": "every graph's metadata_props",
                    "digest": "sha256 of this manifest as canonical JSON (sorted keys, no whitespace, ASCII), "
                              f"without {list(UNBOUND_FIELDS)}"},
        "files": {},
        "parity": None,
    }
    if vocab is not None:
        manifest["language"]["vocab"] = manifest_entry(vocab)
    return manifest


def write_manifest(directory: Path, manifest: dict) -> None:
    """Hash every file in the bundle but the manifest itself, then write the manifest atomically.

    Files already hashed by an earlier write of this staging directory keep their hash: export
    writes the manifest twice (before parity, then with its summary) and only parity.json is new;
    re-reading 3.7 GB of teacher graphs for the second write would cost seconds for nothing.
    """
    known = manifest.get("files", {})
    manifest["files"] = {
        name: known.get(name) or sha256_file(p)
        for p in sorted(directory.rglob("*")) if p.is_file() and p.name != MANIFEST_NAME
        for name in [str(p.relative_to(directory))]
    }
    tmp = directory / (MANIFEST_NAME + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, directory / MANIFEST_NAME)


def metadata_props(loaded, opset: int, precision: str) -> dict[str, str]:
    """The key facts every graph carries in ONNX metadata_props, so Netron shows them."""
    config = loaded.config
    return {
        "rtvla_edge.version": __version__,
        "rtvla_edge.profile": str(loaded.metadata.get("profile")),
        "rtvla_edge.kind": config.kind,
        "rtvla_edge.precision": precision,
        "rtvla_edge.opset": str(opset),
        "rtvla_edge.coordinate_frame": "ego: x forward, y right, metres",
        "rtvla_edge.preprocess": json.dumps(to_dict(config.preprocess)),
        "rtvla_edge.stop_ids": json.dumps(list(config.language.stop_ids)),
    }
