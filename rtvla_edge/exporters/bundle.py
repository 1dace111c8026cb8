"""Export: checkpoint -> a verified deployment bundle directory (design.md section 3).

    load the checkpoint (and check --images, --tokenizer, --vocab, --sign before minutes of work)
    export every graph into a staging directory (exporters.student / exporters.teacher)
    bind the manifest into the graphs, hash everything, write the manifest (exporters.manifest)
    parity against the checkpoint on the opened staging bundle (validate.parity_runs)
    publish: sign, swap into place (exporters.publishing)

A failed or interrupted export (SIGINT, SIGTERM) leaves nothing behind at the output path, and
`--force` replaces only a bundle, never a directory that holds anything else. Every graph carries
the digest of the manifest (`runtime.binding`), so no manifest field can be edited unnoticed;
`sign` adds an Ed25519 signature over the manifest (`runtime.signature`).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from rtvla_edge.core.config import StudentConfig
from rtvla_edge.core.errors import ExportError, ParityError
from rtvla_edge.core.scenes import read_image_folder
from rtvla_edge.exporters.manifest import (DEFAULT_OPSET, PARITY_NAME, TOKENIZER_NAME, build_manifest, check_opset,
                                           metadata_props, write_manifest)
from rtvla_edge.exporters.publishing import Publication
from rtvla_edge.exporters.vocabulary import vocabulary_for_export
from rtvla_edge.models.checkpoint import LoadedCheckpoint, load_checkpoint
from rtvla_edge.runtime.binding import bind_graphs
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.vocabulary import VOCAB_NAME
from rtvla_edge.validate.compare import ParityReport
from rtvla_edge.validate.parity_runs import PARITY_TOKENS, bundle_parity
from rtvla_edge.validate.tolerances import tolerance_for


@dataclass
class ExportResult:
    bundle: Path
    manifest: dict
    report: ParityReport
    seconds: float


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
    publication = Publication(out, force=force, inputs=inputs, sign=sign, progress=progress).prepare()
    if images is not None:
        read_image_folder(images)  # fail before minutes of export, not after
    if tokenizer is not None:
        _check_tokenizer(Path(tokenizer))
    progress(f"load {checkpoint}")
    loaded = load_checkpoint(checkpoint, profile)
    kept = _vocabulary(loaded, vocab, tokenizer)
    precision = "fp32"
    tolerance, tolerance_source = tolerance_for(loaded, profile, precision)
    with publication.staged() as built:
        specs = _export_graphs(loaded, built, opset, precision, progress, fuse_rope, kept)
        if tokenizer is not None:
            shutil.copyfile(tokenizer, built / TOKENIZER_NAME)
        elif loaded.tokenizer_json is not None:  # the checkpoint's own (an import stores the source's)
            (built / TOKENIZER_NAME).write_text(loaded.tokenizer_json, encoding="utf-8")
        if kept is not None:
            kept.save(built / VOCAB_NAME)
        shipped = tokenizer is not None or loaded.tokenizer_json is not None
        manifest = build_manifest(loaded, specs, opset, precision, TOKENIZER_NAME if shipped else None, kept)
        bind_graphs(built, manifest)  # before hashing: the graphs' hashes cover the digest they hold
        write_manifest(built, manifest)
        progress(f"validate: parity against {Path(checkpoint).name} on {samples} samples")
        # The model is needed no more once torch's side is computed: a teacher's is then dropped.
        report = bundle_parity(loaded, open_bundle(built), tolerance, samples, images, parity_tokens, release_model=True)
        report.tolerance_source = tolerance_source
        (built / PARITY_NAME).write_text(json.dumps(report.to_json(), indent=2) + "\n")
        if not report.passed:
            raise ParityError("export: parity failed, no bundle written: " + "; ".join(report.failures()), report)
        manifest["parity"] = report.summary()
        write_manifest(built, manifest)
    return ExportResult(out, manifest, report, time.perf_counter() - start)


def _vocabulary(loaded: LoadedCheckpoint, vocab, tokenizer):
    """The checked vocabulary of `export --vocab` (before minutes of export), or None."""
    if vocab is None:
        return None
    if not isinstance(loaded.config, StudentConfig):
        raise ExportError("--vocab prunes the student's decoder; a teacher bundle keeps its full vocabulary")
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


def _check_tokenizer(path: Path) -> None:
    try:
        from tokenizers import Tokenizer

        Tokenizer.from_file(str(path))
    except ModuleNotFoundError:
        raise ExportError("--tokenizer needs the `tokenizers` package (pip install tokenizers)") from None
    except Exception as exc:  # tokenizers raises a bare Exception for unreadable files
        raise ExportError(f"--tokenizer {path}: expected a Hugging Face tokenizer.json, could not load it ({exc})") from None
