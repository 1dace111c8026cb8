"""`--precision auto`: measure every precision of every graph on this machine, keep per graph the
fastest one that passes, then build that bundle through the normal gated path.

    for p in the target's ladder (fp32, int8, int4; fp16 only on a GPU target):
        convert every graph to p (a candidate bundle in a scratch directory)
        measure its figures against the fp32 checkpoint (the gates' own metrics) and its speed here
    per graph: the fastest candidate whose figures pass the profile's gates of that precision and
               the user's bounds (--max-path-error on the driving graph, --min-token-agreement on
               the decoder: the trained judge's greedy agreement where it ran, else the bundle's own)
    quantize_bundle(..., graph_precisions=choice, limit_overrides=the user's bounds,
                    reuse_graphs=the candidates: the chosen graphs are copied, not converted again)

Speed is each graph alone (driving: ms/frame; resampler: ms/call; decoder: prefill + ms/token
over 16 tokens, combined as prompt + 64 tokens), medians after warm-up, in one process, on the
target's sessions. On a target that needs its own gates (OpenVINO, runtime/gated_targets.py) every
candidate is made, timed and judged there: the int8 search runs its candidates on the target and on
onnxruntime (quantize/candidates.py), and a graph's verdict needs both the gates on onnxruntime and the target's
(fp32 graphs by its [gate], so the fp32 graph at the bf16 hint is a candidate of its own).
"""

from __future__ import annotations

import dataclasses
import shutil
import statistics
import time
import uuid
from pathlib import Path

import numpy as np

from rtvla_edge.core.profiles import METRICS
from rtvla_edge.exporters.bundle import export_bundle
from rtvla_edge.exporters.publishing import check_output_dir
from rtvla_edge.models.checkpoint import load_checkpoint
from rtvla_edge.quantize.bundle import quantize_bundle
from rtvla_edge.quantize.calibration import Calibration
from rtvla_edge.quantize.candidates import for_target
from rtvla_edge.quantize.convert import DecoderSource, convert_graph
from rtvla_edge.quantize.derive import write_derived
from rtvla_edge.quantize.judge import trained_decoder_figures
from rtvla_edge.quantize.precision import GPU_PROVIDERS, GRAPH_PRECISION, GRAPHS, int8_reduce_range
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import Bundle, as_bundle, open_bundle
from rtvla_edge.runtime.session import open_graph
from rtvla_edge.runtime.targets import gates_per_target, load_target
from rtvla_edge.validate.gate_runs import TARGET_GRAPHS, language_trained, run_gates, target_gates
from rtvla_edge.validate.held_out import HeldOutText, held_out_text
from rtvla_edge.validate.parity_runs import driving_feed
from rtvla_edge.validate.tolerances import limits_for, reference_profile

DECODE_TOKENS = 64  # the decoder's figure of merit: prefill + 64 tokens, as the speed goals count it


def candidates(target_providers: tuple[str, ...]) -> list[str]:
    gpu = any(p in GPU_PROVIDERS for p in target_providers)
    return ["fp32", "fp16", "int8", "int4"] if gpu else ["fp32", "int8", "int4"]


def choose_auto(source, checkpoint, output, *, max_path_error: float, min_token_agreement: float | None,
                force: bool = False, progress=lambda m: None, **options):
    """Returns (QuantizeResult of the chosen bundle, the decision table). `source`: the fp32 bundle
    (a directory or an opened Bundle), or None to export one from `checkpoint` first."""
    out = Path(output)
    check_output_dir(out, force)
    reduce_range = int8_reduce_range(options.get("int8_weights", "auto"))  # refused before minutes of export
    scratch = out.parent / f".{out.name}.auto-{uuid.uuid4().hex[:8]}"
    scratch.mkdir()
    try:
        export_options = {k: options.pop(k) for k in ("opset", "tokenizer", "fuse_rope", "vocab") if k in options}
        if source is None:
            source = export_bundle(checkpoint, scratch / "fp32", profile=options.get("profile"),
                                   images=options.get("images"), samples=options.get("samples", 4),
                                   progress=progress, **export_options).bundle
        fp32 = as_bundle(source)  # opened and verified once; every step below is handed this Bundle
        target = load_target(options.get("target", "cpu"))
        loaded = load_checkpoint(checkpoint, options.get("profile"))
        profile = reference_profile(loaded, options.get("profile"))
        calibration = Calibration(fp32.manifest, options.get("calibrate_images"), options.get("calibration_samples", 32))
        overrides = user_bounds(max_path_error, min_token_agreement)
        text = held_out_text(options.get("text"))
        table, converted, measured = [], {}, []
        for precision in candidates(target.providers):
            progress(f"auto: measure {precision}")
            rows, candidate = measure_candidate(fp32, scratch / precision, precision, loaded, profile,
                                                calibration, target, converted, samples=options.get("samples", 4),
                                                images=options.get("images"), text=text,
                                                trained_judge=options.get("trained_judge", True),
                                                reduce_range=reduce_range, bounds=overrides, progress=progress)
            table += rows
            measured.append(candidate)
        choice = decide(table)
        progress("auto: chose " + ", ".join(f"{g} {p}" for g, p in choice.items()))
        result = quantize_bundle(fp32, out, precision="auto", checkpoint=checkpoint, graph_precisions=choice,
                                 limit_overrides=overrides, calibration_feeds=calibration, force=force,
                                 reuse_graphs=measured, progress=progress, **options)
        return result, {"rows": table, "choice": choice, "bounds": overrides}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def user_bounds(max_path_error: float, min_token_agreement: float | None) -> dict[str, dict[str, float]]:
    bounds = {"driving": {"path_max_m": max_path_error}}
    if min_token_agreement is not None:
        bounds["decoder"] = {"greedy_agreement": min_token_agreement}
    return bounds


def measure_candidate(fp32: Bundle, directory: Path, precision: str, loaded, profile, calibration, target,
                      converted: dict, *, samples: int, images, text: HeldOutText, trained_judge: bool,
                      reduce_range: bool, bounds: dict, progress) -> tuple[list[dict], Bundle]:
    """One row per graph that `precision` changes (its figures, its verdict under the gates and the
    user's bounds, its speed), and the candidate bundle they were measured on.

    `converted` maps (graph, graph precision) to (file, recipe) already made for an earlier candidate
    (int4 reuses int8's driving graph and resampler instead of converting them again)."""
    directory.mkdir()
    model = loaded.model
    per_graph = dict(GRAPH_PRECISION[precision])  # int4 bundles carry an int8 driving graph and resampler
    limits = {graph: {**limits_for(profile, own), **tightened(limits_for(profile, own), bounds.get(graph, {}))}
              for graph, own in per_graph.items()}
    decoder = DecoderSource.of(model.decoder, fp32)
    on_target = gates_per_target(target)
    searched_on = for_target(target)

    def make_graph(graph: str, own: str, destination: Path) -> dict:
        if (graph, own) in converted:
            shutil.copyfile(converted[graph, own][0], destination)
        else:
            recipe = convert_graph(graph, own, fp32.path(graph), destination, calibration, limits[graph],
                                   decoder=decoder, reduce_range=reduce_range, candidates=searched_on)
            converted[graph, own] = (destination, recipe)
        return converted[graph, own][1]

    # A derived bundle as quantize_bundle writes one (but ungated), so the final build reuses its graphs.
    write_derived(fp32, directory, per_graph, make_graph, calibration, precision=precision)
    bundle = open_bundle(directory)
    report = None if precision == "fp32" else run_gates(
        model, bundle, per_graph, limits, samples=samples, images=images, tokens=32, text=text,
        language_judgeable=language_trained(loaded.metadata),
        decoder_judge=trained_decoder_figures if trained_judge else None, source=profile.name, progress=progress)
    there = None if not on_target else target_gates(
        model, bundle, target, per_graph, {g: limits[g] for g, own in per_graph.items() if own != "fp32"},
        samples=samples, images=images, tokens=4, source=profile.name, overrides=bounds)
    speed = graph_speeds(bundle, target)
    rows = []
    for graph in GRAPHS:
        if precision != "fp32" and per_graph[graph] != precision:
            continue
        judged = [r for r in (report, there if graph in TARGET_GRAPHS else None) if r is not None]
        checks = [c for r in judged for c in r.checks if c.graph == graph]
        verdicts = [r.graph_passed(graph) for r in judged]
        rows.append({"graph": graph, "precision": precision, "ms": speed[graph],
                     "figures": {} if report is None else _graph_figures(report, graph),
                     "target_figures": {} if there is None else there.figures.get(graph, {}),
                     "verdict": False if False in verdicts else None if None in verdicts else True,
                     "failures": [c.describe() for c in checks if c.passed is False],
                     "not_judged": [c.describe() for c in checks if c.passed is None]})
    return rows, bundle


def _graph_figures(report, graph: str) -> dict:
    """One graph's figures; the decoder's with its trained judges' beside them."""
    figures = dict(report.figures.get(graph, {}))
    if graph == "decoder" and report.figures.get("judges"):
        figures["judges"] = report.figures["judges"]
    return figures


def tightened(limits: dict, bounds: dict) -> dict:
    """The user's bounds where they are stricter than the profile's limits."""
    return {metric: (min if METRICS[metric][1] == "max" else max)(limits.get(metric, bound), bound)
            for metric, bound in bounds.items()}


def decide(table: list[dict]) -> dict[str, str]:
    """Per graph, the fastest row whose gates passed (the user's bounds included); fp32 when none did."""
    choice = {}
    for graph in GRAPHS:
        rows = [r for r in table if r["graph"] == graph]
        passing = [r for r in rows if r["verdict"] is True]
        choice[graph] = min(passing, key=lambda r: r["ms"])["precision"] if passing else "fp32"
        for row in rows:
            row["chosen"] = row["precision"] == choice[graph]
    return choice


def graph_speeds(bundle, target, warmup: int = 3, iters: int = 10) -> dict[str, float]:
    """ms per call of each graph alone; the decoder as prefill + DECODE_TOKENS x ms/token. The
    sessions open to be measured (`gating`): a candidate is gated on the target after, if chosen."""
    config = dataclasses.replace(target.session_config(), gating=True)
    feed = driving_feed(bundle, 1, None)
    driving, _ = open_graph(bundle, "driving", config)
    driving_ms = _median_ms(lambda: driving.run(None, feed), warmup, iters)
    language = LanguageRunner(bundle, config)
    visual = driving.run(["visual_tokens"], feed)[0]
    resampler_ms = _median_ms(lambda: language.latents(visual), warmup, iters)
    commentary = [language.generate(visual, 17, stop_ids=()) for _ in range(warmup + 3)][warmup:]
    token_ms = statistics.median(t for c in commentary for t in c.token_ms)
    prefill_ms = statistics.median(c.prefill_ms for c in commentary)
    return {"driving": driving_ms, "resampler": resampler_ms, "decoder": prefill_ms + DECODE_TOKENS * token_ms,
            "decoder_token_ms": token_ms, "decoder_prefill_ms": prefill_ms}


def _median_ms(fn, warmup: int, iters: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def format_table(table: dict) -> str:
    """The table auto decided from, for stderr (or stdout without --json): each candidate's speed,
    its headline figures and why it was chosen, passed over or refused."""
    header = f"{'graph':<10} {'precision':<9} {'ms':>9}  {'path max m':>10} {'kl mean':>9}  verdict"
    lines = ["precision auto: per graph, the fastest that passes its gates (" + ", ".join(
        f"{g}: {', '.join(f'{k} {v:g}' for k, v in b.items())}" for g, b in table["bounds"].items()) + ")", header]
    for r in table["rows"]:
        path, kl = r["figures"].get("path_max_m"), _worst_kl(r["figures"])
        if r["verdict"] is True:
            verdict = "CHOSEN" if r["chosen"] else "pass (slower)"
        elif r["verdict"] is False:
            verdict = "fails: " + "; ".join(r["failures"])
        else:
            verdict = "not chosen: cannot judge (" + "; ".join(r["not_judged"][:2] or ["no check judged it"]) + ")"
        lines.append(f"{r['graph']:<10} {r['precision']:<9} {r['ms']:9.2f}  "
                     f"{'-' if path is None else f'{path:10.4f}':>10} {'-' if kl is None else f'{kl:9.4f}':>9}  {verdict}")
    return "\n".join(lines)


def _worst_kl(figures: dict) -> float | None:
    """The largest kl_mean of the bundle's decoder and its trained judges, where measured."""
    values = [figures.get("kl_mean")] + [judged.get("kl_mean") for judged in figures.get("judges", {}).values()]
    values = [v for v in values if v is not None]
    return max(values) if values else None
