"""`rtvla-edge validate`: prove an existing bundle against a checkpoint, at the bundle's own precision.

    open and verify the bundle (hashes, binding, signature)      one open, before any inference
    check --images and --report, load the checkpoint, compare its sha256 with the manifest's
    fp32:              element parity (validate.parity_runs), and the manifest's preprocessing
                       and camera against the checkpoint's config
    fp16, int8, int4:  the task-level gates of each graph's precision (validate.gate_runs)
    --provider T:      the sessions open on target T; on a backend of its own (OpenVINO at f32 or at its
                       bf16 hint) the bundle is judged there instead, under the target's name: fp32
                       graphs by the target's [gate], reduced ones by their precision's gates
                       (gate_runs.target_gates); the report says whether the manifest records that
                       target (runtime/gated_targets.py), without which the runtime refuses it there

It reads the bundle only: a deployed, read-only bundle validates; the JSON report goes to
`report_path` when given (atomically), never into the bundle.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

from rtvla_edge.core.config import StudentConfig
from rtvla_edge.core.errors import OutputDirError, PrecisionError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.core.scenes import read_image_folder
from rtvla_edge.models.checkpoint import load_checkpoint
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.gated_targets import GATED_ON, execution_key, gated_keys
from rtvla_edge.runtime.targets import gates_per_target, load_target, target_hint
from rtvla_edge.validate.compare import ParityReport, format_report
from rtvla_edge.validate.gate_runs import language_trained, run_gates, target_gates
from rtvla_edge.validate.gates import GateReport, format_gates
from rtvla_edge.validate.held_out import held_out_text
from rtvla_edge.validate.parity_runs import PARITY_SESSIONS, PARITY_TOKENS, bundle_parity, manifest_mismatches
from rtvla_edge.validate.tolerances import limits_for, reduced_limits, reference_profile, tolerance_for


@dataclass
class ValidateResult:
    report: ParityReport | GateReport  # fp32 parity, or the gates of a reduced precision
    saved: Path | None  # where the JSON report was written, when asked for
    checkpoint_matches: bool  # the checkpoint is the one the bundle was exported from
    target: str | None = None  # the target whose sessions ran the bundle; None: onnxruntime CPU, as exported

    @property
    def verdict(self) -> str:
        """What was proven: "parity" (fp32) or "gate" (a reduced precision)."""
        return "gate" if isinstance(self.report, GateReport) else "parity"

    @property
    def failed(self) -> bool:
        """Parity failed, or a gate did (a gate that could not judge its model is no failure)."""
        return self.report.failed if isinstance(self.report, GateReport) else not self.report.passed

    def text(self) -> str:
        return format_gates(self.report) if isinstance(self.report, GateReport) else format_report(self.report)


def validate_bundle(bundle_dir: str | Path, checkpoint: str | Path, *, profile: str | None = None, samples: int = 4,
                    images: str | Path | None = None, report_path: str | Path | None = None, trusted_keys=None,
                    tokens: int = PARITY_TOKENS, text: str | Path | None = None, decoder_judge=None,
                    target: str | None = None, progress=lambda message: None) -> ValidateResult:
    """Re-run the proof of an existing bundle against a checkpoint, preprocessing as its manifest says
    (what the runtime does). text: the held-out text of a reduced bundle's language gates (None: the
    shipped default); decoder_judge: a reduced decoder's trained judges (validate.gate_runs.run_gates);
    target: a target name or .toml whose sessions run the bundle (None: onnxruntime CPU)."""
    bundle_dir = Path(bundle_dir)
    report_path = check_report_path(report_path)
    resolved = load_target(target) if target is not None else None  # a bad name fails before any work
    sessions = PARITY_SESSIONS if resolved is None else dataclasses.replace(resolved.session_config(), spin=False)
    held_out = held_out_text(text)
    progress(f"verify {bundle_dir}")
    bundle = open_bundle(bundle_dir, trusted_keys)  # hashes first: a tampered file is named before any inference
    if images is not None:
        read_image_folder(images)
    progress(f"load {checkpoint}")
    loaded = load_checkpoint(checkpoint, profile)
    matches = sha256_file(Path(checkpoint)) == bundle.manifest["model"]["checkpoint"]["sha256"]
    if not matches:
        progress(f"warning: {checkpoint} is not the checkpoint this bundle was exported from")
    precision = bundle.manifest["precision"]
    per_graph = {graph: entry.get("precision", "fp32") for graph, entry in bundle.manifest["graphs"].items()}
    if resolved is not None and gates_per_target(resolved):
        if not isinstance(loaded.config, StudentConfig):
            raise PrecisionError(f"validate --provider {resolved.name}: its gates judge a student bundle's graphs; "
                                 f"this is a {type(loaded.config).__name__} bundle, which cannot be gated there")
        gate_profile = reference_profile(loaded, profile)
        progress(f"gates on target {resolved.name} on {samples} samples")
        report = target_gates(loaded.model, bundle, resolved, per_graph, reduced_limits(gate_profile, per_graph),
                              samples=samples, images=images, tokens=tokens, source=gate_profile.name)
        key = execution_key(target_hint(resolved))
        recorded = key in gated_keys(bundle.manifest)
        report.notes.append(f"the manifest's {GATED_ON} {'records' if recorded else 'does not record'} {key}: the "
                            f"runtime {'runs' if recorded else 'refuses'} it there")
    elif precision == "fp32":
        tolerance, source = tolerance_for(loaded, profile, precision)
        progress(f"parity on {samples} samples")
        report = bundle_parity(loaded, bundle, tolerance, samples, images, session_config=sessions)
        report.tolerance_source = source
        report.manifest_mismatches = manifest_mismatches(loaded.config, bundle)
    else:
        gate_profile = reference_profile(loaded, profile)
        limits = {graph: limits_for(gate_profile, p) for graph, p in per_graph.items()}
        progress(f"gates ({precision}) on {samples} samples")
        report = run_gates(loaded.model, bundle, per_graph, limits, samples=samples, images=images, tokens=tokens,
                           text=held_out, language_judgeable=language_trained(loaded.metadata),
                           decoder_judge=decoder_judge, source=gate_profile.name, progress=progress,
                           session_config=sessions)
    name = resolved.name if resolved else None
    write_report(report_path, {**report.to_json(), "checkpoint": str(checkpoint), "checkpoint_matches_export": matches,
                               "target": name})
    return ValidateResult(report, report_path, matches, name)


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
