"""Export: checkpoint -> a verified deployment bundle directory (design.md section 3).

The bundle is assembled in a hidden sibling directory and renamed into place only after every
graph exported, passed `onnx.checker`, and passed parity against the checkpoint: a failed or
interrupted export (SIGINT, SIGTERM) leaves nothing behind at the output path, and `--force`
replaces only a bundle, never a directory that holds anything else (`rtvla_edge.publish`).
Every graph carries the digest of the manifest (`runtime.binding`), so no manifest field can be
edited unnoticed; `sign` adds an Ed25519 signature over the manifest (`runtime.signature`).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from rtvla_edge import __version__
from rtvla_edge.checkpoint import LoadedCheckpoint, load_checkpoint
from rtvla_edge.config import StudentConfig, to_dict
from rtvla_edge.errors import ExportError, OutputDirError, ParityError
from rtvla_edge.parity import ParityReport
from rtvla_edge.parity_runs import PARITY_TOKENS
from rtvla_edge.profiles import Tolerance, load_profile
from rtvla_edge.publish import check_target, remove_stale, staging, swap_in, terminate_as_exit
from rtvla_edge.runtime.binding import BINDING_KEY, UNBOUND_FIELDS, bind_graphs
from rtvla_edge.runtime.manifest import BUNDLE_FORMAT, MANIFEST_NAME, SCHEMA_VERSION, is_bundle_dir, sha256_file
from rtvla_edge.runtime.preprocess import describe as describe_preprocess
from rtvla_edge.scenes import read_image_folder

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


@dataclass
class ExportResult:
    bundle: Path
    manifest: dict
    report: ParityReport
    seconds: float


def tolerance_for(loaded: LoadedCheckpoint, profile: str | None, precision: str) -> tuple[Tolerance, str]:
    """Parity tolerances from the profile the checkpoint was made from (or --profile).

    A checkpoint that names no built-in profile (training code, a custom TOML) is held to the
    built-in profile of its kind; the report names the profile that set the bar either way.
    """
    name = profile
    if name is None and loaded.metadata.get("profile_source") == "builtin":
        name = loaded.metadata.get("profile")
    if name is None:  # a custom TOML may not exist on this machine; the kind's default sets the bar
        name = "rtvla-small" if isinstance(loaded.config, StudentConfig) else "simlingo"
    source = load_profile(name)
    return source.tolerance(precision), source.name


def check_output_dir(out: Path, force: bool, inputs=()) -> None:
    """What export may write or, with `force`, replace (rtvla_edge.publish.check_target)."""
    check_target(out, force=force, is_ours=is_bundle_dir, kind="bundle", inputs=inputs)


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


def build_manifest(loaded: LoadedCheckpoint, specs, opset: int, precision: str, tokenizer: str | None,
                   vocab=None) -> dict:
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
        from rtvla_edge.vocab import manifest_entry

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


def metadata_props(loaded: LoadedCheckpoint, opset: int, precision: str) -> dict[str, str]:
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


def export_bundle(checkpoint: str | Path, out: str | Path, *, profile: str | None = None, opset: int = DEFAULT_OPSET,
                  images: str | Path | None = None, tokenizer: str | Path | None = None, samples: int = 4,
                  force: bool = False, fuse_rope: bool = False, parity_tokens: int = PARITY_TOKENS,
                  sign: str | Path | None = None, vocab: str | Path | None = None,
                  progress=lambda message: None) -> ExportResult:
    """Export, check and prove a bundle; `parity_tokens` greedy tokens are compared (32 by default;
    fewer only where time forbids, e.g. the demo's true-size teacher, and the report says how many).

    sign: an Ed25519 private key file; the bundle then carries manifest.sig.
    vocab: a vocabulary file (`rtvla-edge vocab build`) pruning the student's decoder to its ids;
    it needs `tokenizer`, the one it was built with. Parity then checks greedy tokens against the
    checkpoint's full head restricted to those ids."""
    start = time.perf_counter()
    out = Path(out)
    opset = check_opset(opset)
    inputs = [("the checkpoint", Path(checkpoint))]
    inputs += [("the --images folder", Path(images))] if images is not None else []
    inputs += [("the tokenizer", Path(tokenizer))] if tokenizer is not None else []
    for line in remove_stale(out):  # first: a crashed swap's bundle, put back, is what --force would replace
        progress(line)
    check_output_dir(out, force, inputs)
    signing_key = None
    if sign is not None:  # a bad key fails now, not after minutes of export
        from rtvla_edge.runtime.signature import load_private_key

        signing_key = load_private_key(sign)
    if images is not None:
        read_image_folder(images)  # fail before minutes of export, not after
    if tokenizer is not None:
        _check_tokenizer(Path(tokenizer))
    progress(f"load {checkpoint}")
    loaded = load_checkpoint(checkpoint, profile)
    kept = _vocabulary(loaded, vocab, tokenizer)
    precision = "fp32"
    tolerance, tolerance_source = tolerance_for(loaded, profile, precision)
    with terminate_as_exit():  # SIGTERM unwinds like SIGINT: the finally below removes the staging dir
        built = staging(out)
        try:
            specs = _export_graphs(loaded, built, opset, precision, progress, fuse_rope, kept)
            if tokenizer is not None:
                shutil.copyfile(tokenizer, built / TOKENIZER_NAME)
            elif loaded.tokenizer_json is not None:  # the checkpoint's own (an import stores the source's)
                (built / TOKENIZER_NAME).write_text(loaded.tokenizer_json, encoding="utf-8")
            if kept is not None:
                from rtvla_edge.vocab import VOCAB_NAME

                kept.save(built / VOCAB_NAME)
            shipped = tokenizer is not None or loaded.tokenizer_json is not None
            manifest = build_manifest(loaded, specs, opset, precision, TOKENIZER_NAME if shipped else None, kept)
            bind_graphs(built, manifest)  # before hashing: the graphs' hashes cover the digest they hold
            write_manifest(built, manifest)
            progress(f"validate: parity against {Path(checkpoint).name} on {samples} samples")
            report = run_parity(loaded, built, tolerance, samples, images, parity_tokens)
            report.tolerance_source = tolerance_source
            (built / PARITY_NAME).write_text(json.dumps(report.to_json(), indent=2) + "\n")
            if not report.passed:
                raise ParityError("export: parity failed, no bundle written: " + "; ".join(report.failures()), report)
            manifest["parity"] = report.summary()
            write_manifest(built, manifest)
            if signing_key is not None:
                from rtvla_edge.runtime.signature import sign_manifest

                progress(f"sign manifest.json with key {sign_manifest(built, signing_key)}")
            progress(f"save {out}")
            check_output_dir(out, force, inputs)  # again: the directory may have changed meanwhile
            swap_in(built, out)
        finally:
            if built.exists():
                shutil.rmtree(built, ignore_errors=True)
    return ExportResult(out, manifest, report, time.perf_counter() - start)


def _vocabulary(loaded: LoadedCheckpoint, vocab, tokenizer):
    """The checked vocabulary of `export --vocab` (before minutes of export), or None."""
    if vocab is None:
        return None
    if not isinstance(loaded.config, StudentConfig):
        raise ExportError("--vocab prunes the student's decoder; a teacher bundle keeps its full vocabulary")
    from rtvla_edge.vocab import vocabulary_for_export

    return vocabulary_for_export(vocab, tokenizer, loaded.config, tokenizer_json=loaded.tokenizer_json)


def _export_graphs(loaded: LoadedCheckpoint, directory: Path, opset: int, precision: str, progress, fuse_rope: bool,
                   vocab=None):
    props = metadata_props(loaded, opset, precision)
    if isinstance(loaded.config, StudentConfig):
        from rtvla_edge.exporters.student import export_student

        if vocab is not None:
            props["rtvla_edge.vocab"] = json.dumps({"size": len(vocab), "ids_sha256": vocab.sha256})
        return export_student(loaded.model, directory, opset, props, progress, fuse_rope=fuse_rope,
                              kept_ids=None if vocab is None else vocab.ids)
    if fuse_rope:
        raise ExportError("--fuse-rope applies to the student's EVA-02 encoder; the teacher (InternViT) has no RoPE")
    from rtvla_edge.exporters.teacher import export_teacher

    return export_teacher(loaded.model, directory, opset, props, progress)


def run_parity(loaded: LoadedCheckpoint, bundle_dir: Path, tolerance: Tolerance, samples: int, images,
               tokens: int = PARITY_TOKENS) -> ParityReport:
    from rtvla_edge.runtime.manifest import open_bundle

    bundle = open_bundle(bundle_dir)
    if isinstance(loaded.config, StudentConfig):
        from rtvla_edge.parity_runs import student_parity

        return student_parity(loaded.model, bundle, tolerance, samples, images, tokens)
    from rtvla_edge.parity_runs import teacher_parity

    return teacher_parity(loaded.model, bundle, tolerance, samples, images, tokens)


def _check_tokenizer(path: Path) -> None:
    try:
        from tokenizers import Tokenizer

        Tokenizer.from_file(str(path))
    except ModuleNotFoundError:
        raise ExportError("--tokenizer needs the `tokenizers` package (pip install tokenizers)") from None
    except Exception as exc:  # tokenizers raises a bare Exception for unreadable files
        raise ExportError(f"--tokenizer {path}: expected a Hugging Face tokenizer.json, could not load it ({exc})") from None


@dataclass
class ValidateResult:
    report: ParityReport
    saved: Path | None  # where the JSON report was written, when asked for
    checkpoint_matches: bool  # the checkpoint is the one the bundle was exported from


def validate_bundle(bundle_dir: str | Path, checkpoint: str | Path, *, profile: str | None = None, samples: int = 4,
                    images: str | Path | None = None, report_path: str | Path | None = None, trusted_keys=None,
                    progress=lambda message: None) -> ValidateResult:
    """Re-run parity of an existing bundle against a checkpoint, preprocessing as its manifest says
    (what the runtime does). Reads the bundle only: a deployed, read-only bundle validates; the JSON
    report goes to `report_path` when given (atomically), never into the bundle."""
    from rtvla_edge.parity_runs import manifest_mismatches
    from rtvla_edge.runtime.manifest import open_bundle

    bundle_dir = Path(bundle_dir)
    report_path = check_report_path(report_path)
    progress(f"verify {bundle_dir}")
    bundle = open_bundle(bundle_dir, trusted_keys)  # hashes first: a tampered file is named before any inference
    if images is not None:
        read_image_folder(images)
    progress(f"load {checkpoint}")
    loaded = load_checkpoint(checkpoint, profile)
    matches = sha256_file(Path(checkpoint)) == bundle.manifest["model"]["checkpoint"]["sha256"]
    if not matches:
        progress(f"warning: {checkpoint} is not the checkpoint this bundle was exported from")
    tolerance, source = tolerance_for(loaded, profile, bundle.manifest["precision"])
    progress(f"parity on {samples} samples")
    report = run_parity(loaded, bundle_dir, tolerance, samples, images)
    report.tolerance_source = source
    report.manifest_mismatches = manifest_mismatches(loaded.config, bundle)
    write_report(report_path, {**report.to_json(), "checkpoint": str(checkpoint), "checkpoint_matches_export": matches})
    return ValidateResult(report, report_path, matches)


def check_report_path(report_path: str | Path | None) -> Path | None:
    """Where `validate --report` will write, checked before any inference."""
    if report_path is None:
        return None
    report_path = Path(report_path)
    if report_path.is_dir() or not report_path.parent.is_dir():
        raise OutputDirError(f"--report {report_path}: expected a file path in an existing directory")
    return report_path


def write_report(report_path: Path | None, data: dict) -> None:
    """The JSON report, atomically, where the user asked (never into the bundle: it may be read-only)."""
    if report_path is None:
        return
    tmp = report_path.with_name(f".{report_path.name}.tmp")
    try:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        os.replace(tmp, report_path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputDirError(f"--report {report_path}: could not be written ({exc.strerror})") from None
