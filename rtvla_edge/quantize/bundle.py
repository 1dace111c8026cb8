"""Reduced-precision bundles: derive one from a verified fp32 bundle, gate it, publish it.

    fp32 bundle --per graph: copy | convert_fp16 | quantize_driving_int8 | MatMulNBits 8/4-bit-->
        staging --gates vs the fp32 checkpoint (+ the trained-decoder judge)--> renamed into place

The manifest keeps the fp32 bundle's contract (same graph I/O, same runner) and adds, per graph,
`precision`, `recipe` (and the driving graph's `calibration`) and the `gate` it passed; the top
level gets the bundle's `precision` and `derived_from`. Each graph's ONNX metadata_props carries
`rtvla_edge.precision` too. A failed gate leaves nothing at the output path. Published as export
publishes (exporters.publishing): guarded --force, staged, signed, swapped in.
"""

from __future__ import annotations

import json
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from rtvla_edge.core.config import StudentConfig
from rtvla_edge.core.errors import BundleError, ParityError, PrecisionError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.exporters.bundle import export_bundle
from rtvla_edge.exporters.manifest import write_manifest
from rtvla_edge.exporters.publishing import Publication, check_output_dir
from rtvla_edge.models.checkpoint import load_checkpoint
from rtvla_edge.quantize.calibration import Calibration
from rtvla_edge.quantize.candidates import ONNXRUNTIME_CPU, for_target, label
from rtvla_edge.quantize.convert import DecoderSource, convert_graph
from rtvla_edge.quantize.derive import derived_from, write_derived
from rtvla_edge.quantize.judge import trained_decoder_figures
from rtvla_edge.quantize.precision import GRAPH_PRECISION, GRAPHS, check_precision, check_target, int8_reduce_range
from rtvla_edge.runtime.gated_targets import GATED_ON
from rtvla_edge.runtime.manifest import Bundle, as_bundle, open_bundle
from rtvla_edge.runtime.openvino_backend import import_openvino
from rtvla_edge.runtime.targets import gated_on_entry, gates_per_target, load_target
from rtvla_edge.validate.gate_runs import language_trained, run_gates, target_gates
from rtvla_edge.validate.gates import GateReport
from rtvla_edge.validate.held_out import HeldOutText, held_out_text
from rtvla_edge.validate.tolerances import limits_for, reduced_limits, reference_profile

GATES_NAME = "gates.json"
DEFAULT_CALIBRATION_SAMPLES = 32


@dataclass
class QuantizeResult:
    bundle: Path
    manifest: dict
    gates: GateReport
    seconds: float
    target_gates: GateReport | None = None  # on a target that needs its own gates (OpenVINO): its verdict


def quantize_bundle(source: str | Path | Bundle, out: str | Path, *, precision: str, checkpoint: str | Path,
                    profile: str | None = None, graph_precisions: dict[str, str] | None = None,
                    calibrate_images: str | Path | None = None,
                    calibration_samples: int = DEFAULT_CALIBRATION_SAMPLES, samples: int = 4,
                    images: str | Path | None = None, tokens: int = 32, target: str = "cpu",
                    trained_judge: bool = True, force: bool = False, limit_overrides: dict | None = None,
                    int8_weights: str = "auto", reuse_graphs=None, calibration_feeds: Calibration | None = None,
                    sign: str | Path | None = None, text: str | Path | None = None,
                    progress=lambda message: None) -> QuantizeResult:
    """Derive a `precision` bundle from the fp32 bundle `source` (a directory, or a Bundle already
    opened and verified); gates judged against `checkpoint`.

    graph_precisions: per-graph precisions (what `--precision auto` chose); default: the ladder's.
    limit_overrides: graph -> bounds the user set (auto's --max-path-error, --min-token-agreement),
    applied on top of the profile's gates, the stricter of the two winning.
    sign: an Ed25519 private key file; the bundle then carries manifest.sig (as `export --sign`).
    int8_weights: the int8 driving graph's weight range, auto | 7bit | 8bit (precision.INT8_WEIGHTS).
    reuse_graphs: a reduced bundle derived from the same fp32 bundle, or several (directories or
    opened Bundles; the first that has a graph wins); each of its graphs at the precision this
    derivation needs, made from the same calibration and weight range, is copied instead of
    converted again (int4 after int8: the driving graph's search and the resampler; auto's choice
    from its candidates). A graph that does not match is converted as usual; the gates judge the
    new bundle either way.
    text: the held-out text the language gates are measured on (None: the shipped default).
    """
    start = time.perf_counter()
    check_precision(precision)
    per_graph = dict(graph_precisions or GRAPH_PRECISION.get(precision, {}))
    if not per_graph:
        raise PrecisionError(f"precision {precision!r} needs per-graph precisions (what --precision auto measures)")
    _check_target_precisions(per_graph, target)
    reduce_range = int8_reduce_range(int8_weights)
    held_out = held_out_text(text)  # a bad --text fails now, not after minutes of conversion
    source_dir = source.root if isinstance(source, Bundle) else Path(source)
    publication = Publication(Path(out), force=force, sign=sign, progress=progress,
                              inputs=[("the fp32 bundle", source_dir), ("the checkpoint", Path(checkpoint))]).prepare()
    fp32 = as_bundle(source)
    if fp32.manifest["precision"] != "fp32":
        raise BundleError(f"bundle {source_dir}: expected an fp32 bundle to derive from, found precision "
                          f"{fp32.manifest['precision']!r}")
    calibration = calibration_feeds or Calibration(fp32.manifest, calibrate_images, calibration_samples)
    reusable = _reusable_graphs(reuse_graphs, fp32, per_graph)
    progress(f"load {checkpoint}")
    loaded = load_checkpoint(checkpoint, profile)
    if not isinstance(loaded.config, StudentConfig):
        raise PrecisionError("reduced precision applies to student bundles; the teacher ships at fp32, as SimLingo does")
    if sha256_file(Path(checkpoint)) != fp32.manifest["model"]["checkpoint"]["sha256"]:
        raise BundleError(f"checkpoint {checkpoint} is not the one bundle {source_dir} was exported from "
                          f"(sha256 differs): the gates compare against the fp32 checkpoint of that bundle")
    derivation = _Derivation(fp32, loaded, per_graph, reference_profile(loaded, profile), calibration, precision,
                             target, Path(checkpoint), samples, images, tokens, held_out, trained_judge,
                             limit_overrides, reduce_range, reusable)
    with publication.staged() as built:
        manifest, report, target_report = derivation.into(built, progress)
    return QuantizeResult(publication.out, manifest, report, time.perf_counter() - start, target_report)


def _reusable_graphs(others, fp32: Bundle, per_graph: dict[str, str]) -> dict:
    """graph -> (file, manifest entry) of the first reduced bundle of `others` (a directory or Bundle,
    several, or None) whose graph has the precision `per_graph` asks for; refused (BundleError)
    unless each was derived from `fp32` as it is now (another source's graphs would be judged
    against the wrong checkpoint)."""
    if others is None:
        return {}
    found, expected = {}, derived_from(fp32)["manifest_sha256"]
    for other in [others] if isinstance(others, (str, Path, Bundle)) else others:
        bundle = as_bundle(other)
        made_from = (bundle.manifest.get("derived_from") or {}).get("manifest_sha256")
        if made_from != expected:
            raise BundleError(f"--reuse-graphs {bundle.root}: expected a bundle derived from {fp32.root} as it is "
                              f"now, found one derived from {'another fp32 bundle' if made_from else 'none'}")
        for graph, precision in per_graph.items():
            if graph not in found and precision != "fp32" \
                    and bundle.manifest["graphs"][graph].get("precision") == precision:
                found[graph] = (bundle.path(graph), bundle.manifest["graphs"][graph])
    return found


@dataclass(frozen=True)
class _Derivation:
    """Everything one reduced-precision derivation reads: the fp32 bundle and checkpoint, the
    per-graph precisions, the gate limits and how the gates sample."""

    fp32: Bundle
    loaded: object  # the loaded checkpoint (its model is the gates' reference)
    per_graph: dict
    gate_profile: object  # whose gate limits the graphs meet (validate.tolerances.reference_profile)
    calibration: Calibration
    precision: str
    target: str
    checkpoint: Path
    samples: int
    images: object
    tokens: int
    text: HeldOutText
    trained_judge: bool
    limit_overrides: dict | None
    reduce_range: bool  # the int8 driving graph's 7-bit weights (precision.int8_reduce_range)
    reusable: dict  # graph -> (file, manifest entry) of another derivation's (_reusable_graphs)

    def _reuse(self, graph: str, measured_on: str, progress):
        """(file, entry) to copy for `graph`, or None: the int8 driving graph only where it was made
        from this calibration with this weight range, searched on the backend this bundle is for
        (`measured_on`: quantize/candidates.py); other graphs need no calibration."""
        found = self.reusable.get(graph)
        if found is None:
            return None
        entry = found[1]
        if graph == "driving":
            if entry.get("calibration") != self.calibration.source():
                progress(f"{graph}: not reused from {found[0].parent}: it was calibrated on other frames")
                return None
            if entry["recipe"].get("reduce_range") != self.reduce_range:
                progress(f"{graph}: not reused from {found[0].parent}: its int8 weights have another range")
                return None
            searched_on = entry["recipe"].get("measured_on", ONNXRUNTIME_CPU.label)
            if searched_on != measured_on:
                progress(f"{graph}: not reused from {found[0].parent}: its search ran on {searched_on}, this bundle "
                         f"is for {measured_on}")
                return None
        progress(f"{graph}: reused from {found[0].parent}")
        return found

    def into(self, staging: Path, progress) -> tuple[dict, GateReport, GateReport | None]:
        """Convert every graph into `staging`, bind and hash them, run the gates; the manifest, the
        report and, on a target that needs its own (OpenVINO), the target's report.

        The gates' results go under `parity` (as fp32 parity's summary does): they are measured on the
        bound, hashed graphs, so they cannot be part of the digest those graphs carry. The target's
        entry in `gated_on` is bound (the runtime acts on it): it is written before the gates run,
        and stands because a failed gate leaves no bundle; its figures go to the report it names."""
        limits = {graph: limits_for(self.gate_profile, p) for graph, p in self.per_graph.items()}
        decoder = DecoderSource.of(self.loaded.model.decoder, self.fp32)
        target = load_target(self.target)
        on_target = gated_on_entry(target) if gates_per_target(target) else None
        candidates = for_target(target)

        def make_graph(graph: str, precision: str, destination: Path) -> dict:
            progress(f"{graph}: {precision}")
            reused = self._reuse(graph, label(candidates), progress)
            if reused is not None:
                shutil.copyfile(reused[0], destination)
                return reused[1]["recipe"]
            return convert_graph(graph, precision, self.fp32.path(graph), destination, self.calibration,
                                 limits[graph], decoder=decoder, reduce_range=self.reduce_range, candidates=candidates)

        manifest = write_derived(self.fp32, staging, self.per_graph, make_graph, self.calibration,
                                 precision=self.precision, target=self.target,
                                 created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                 **({GATED_ON: on_target} if on_target else {}))
        progress(f"gates: against {self.checkpoint.name} on {self.samples} samples, {self.tokens} tokens")
        report = run_gates(self.loaded.model, open_bundle(staging), self.per_graph, limits, samples=self.samples,
                           images=self.images, tokens=self.tokens, text=self.text,
                           language_judgeable=language_trained(self.loaded.metadata),
                           decoder_judge=trained_decoder_figures if self.trained_judge else None,
                           source=self.gate_profile.name, overrides=self.limit_overrides, progress=progress)
        (staging / GATES_NAME).write_text(json.dumps(report.to_json(), indent=2) + "\n")
        if report.failed:
            raise ParityError(f"{self.precision}: gate failed, no bundle written: " + "; ".join(report.failures()),
                              report)
        manifest["parity"] = {"passed": report.passed, "precision": self.precision, "kind": "task-level gates",
                              "samples": self.samples, "report": GATES_NAME, "text": self.text.describe(),
                              "checks": [check.to_json() for check in report.checks], "notes": report.notes,
                              "gates": {graph: report.graph_gate(graph) for graph in GRAPHS}}
        target_report = None
        if on_target:
            target_report = self._gate_on_target(target, open_bundle(staging), progress)
            (key, entry), = on_target.items()
            (staging / entry["report"]).write_text(json.dumps({**target_report.to_json(), **entry, "key": key,
                                                               "openvino": import_openvino().__version__}, indent=2) + "\n")
        write_manifest(staging, manifest)
        return manifest, report, target_report

    def _gate_on_target(self, target, staged: Bundle, progress) -> GateReport:
        """The staged bundle's gates run on `target` (gate_runs.target_gates). A failure leaves no
        bundle, as the bundle's own gates' does."""
        progress(f"gates on target {target.name}: against {self.checkpoint.name} on {self.samples} samples")
        report = target_gates(self.loaded.model, staged, target, self.per_graph,
                              reduced_limits(self.gate_profile, self.per_graph), samples=self.samples,
                              images=self.images, tokens=self.tokens, source=self.gate_profile.name,
                              overrides=self.limit_overrides)
        if report.failed:
            raise ParityError(f"{self.precision} on target {target.name}: gate failed, no bundle written: "
                              + "; ".join(report.failures()), report)
        return report


def export_quantized(checkpoint: str | Path, out: str | Path, *, precision: str, force: bool = False,
                     progress=lambda message: None, **options) -> QuantizeResult:
    """`export --precision`: the fp32 bundle (exported and proven as always) into a hidden sibling,
    then derived into `out`; the fp32 staging copy never outlives the call."""
    check_precision(precision)
    _check_target_precisions(GRAPH_PRECISION.get(precision, {}), options.get("target", "cpu"))
    int8_reduce_range(options.get("int8_weights", "auto"))  # refused before the fp32 export's minutes
    out = Path(out)
    check_output_dir(out, force)
    export_options = {k: options.pop(k) for k in ("opset", "tokenizer", "fuse_rope", "vocab") if k in options}
    fp32_dir = out.parent / f".{out.name}.fp32-{uuid.uuid4().hex[:8]}"
    try:
        export_bundle(checkpoint, fp32_dir, profile=options.get("profile"), images=options.get("images"),
                      samples=options.get("samples", 4), progress=progress, **export_options)
        return quantize_bundle(fp32_dir, out, precision=precision, checkpoint=checkpoint, force=force,
                               progress=progress, **options)
    finally:
        shutil.rmtree(fp32_dir, ignore_errors=True)


def _check_target_precisions(per_graph: dict[str, str], target: str) -> None:
    resolved = load_target(target)
    for graph_precision in set(per_graph.values()):
        check_target(graph_precision, resolved.name, resolved.providers)
