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
over 16 tokens, combined as prompt + 64 tokens), medians after warm-up, in one process.
"""

from __future__ import annotations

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
from rtvla_edge.quantize.convert import DecoderSource, convert_graph
from rtvla_edge.quantize.derive import write_derived
from rtvla_edge.quantize.judge import trained_decoder_figures
from rtvla_edge.quantize.precision import GPU_PROVIDERS, GRAPH_PRECISION, GRAPHS, int8_reduce_range
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import Bundle, as_bundle, open_bundle
from rtvla_edge.runtime.session import open_graph
from rtvla_edge.runtime.targets import load_target
from rtvla_edge.validate.gate_runs import student_figures
from rtvla_edge.validate.gates import judge
from rtvla_edge.validate.parity_runs import driving_feed
from rtvla_edge.validate.tolerances import limits_for, reference_profile

DECODE_TOKENS = 64  # the decoder's figure of merit: prefill + 64 tokens, as the speed goals count it


def candidates(target_providers: tuple[str, ...]) -> list[str]:
    gpu = any(p in GPU_PROVIDERS for p in target_providers)
    return ["fp32", "fp16", "int8", "int4"] if gpu else ["fp32", "int8", "int4"]


def graph_precision_for(bundle_precision: str, graph: str) -> str | None:
    p = GRAPH_PRECISION[bundle_precision][graph]
    return p if p == bundle_precision else None  # int4 leaves driving/resampler at int8: not a new candidate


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
        table, converted, measured = [], {}, []
        for precision in candidates(target.providers):
            progress(f"auto: measure {precision}")
            rows, candidate = measure_candidate(fp32, scratch / precision, precision, loaded.model, profile,
                                                calibration, target, converted, samples=options.get("samples", 4),
                                                images=options.get("images"),
                                                trained_judge=options.get("trained_judge", True),
                                                reduce_range=reduce_range, progress=progress)
            table += rows
            measured.append(candidate)
        overrides = user_bounds(max_path_error, min_token_agreement)
        choice = decide(table, overrides)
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
        bounds["decoder"] = {"greedy_agreement_for_auto": min_token_agreement}
    return bounds


def measure_candidate(fp32: Bundle, directory: Path, precision: str, model, profile, calibration, target,
                      converted: dict, *, samples: int, images, trained_judge: bool, reduce_range: bool,
                      progress) -> tuple[list[dict], Bundle]:
    """One row per graph that `precision` changes (its figures, whether they pass, its speed), and the
    candidate bundle they were measured on.

    `converted` maps (graph, graph precision) to (file, recipe) already made for an earlier candidate
    (int4 reuses int8's driving graph and resampler instead of converting them again)."""
    directory.mkdir()
    limits = limits_for(profile, precision)
    decoder = DecoderSource.of(model.decoder, fp32)
    per_graph = dict(GRAPH_PRECISION[precision])  # int4 bundles carry an int8 driving graph and resampler

    def make_graph(graph: str, own: str, destination: Path) -> dict:
        if (graph, own) in converted:
            shutil.copyfile(converted[graph, own][0], destination)
        else:
            recipe = convert_graph(graph, own, fp32.path(graph), destination, calibration, limits, decoder=decoder,
                                   reduce_range=reduce_range)
            converted[graph, own] = (destination, recipe)
        return converted[graph, own][1]

    # A derived bundle as quantize_bundle writes one (but ungated), so the final build reuses its graphs.
    write_derived(fp32, directory, per_graph, make_graph, calibration, precision=precision)
    bundle = open_bundle(directory)
    figures = student_figures(model, bundle, samples, images, clear_margin=limits.get("clear_margin", 0.0))
    if trained_judge and precision != "fp32":
        found, _ = trained_decoder_figures(precision, tokens=32, clear_margin=limits.get("trained_clear_margin", 1.0),
                                           progress=progress)
        figures["decoder"].update(found)
    speed = graph_speeds(bundle, target)
    rows = []
    for graph in GRAPHS:
        if graph_precision_for(precision, graph) is None and precision != "fp32":
            continue
        graph_limits = {m: v for m, v in limits.items() if m in METRICS and METRICS[m][0] == graph}
        if precision in ("fp32", "int4"):  # fp32 is the reference; int4 on SmolLM2 is reported only
            graph_limits = {m: v for m, v in graph_limits.items() if not m.startswith("trained_")}
        verdict = judge(precision, samples, {graph: figures[graph]}, graph_limits)
        rows.append({"graph": graph, "precision": precision, "ms": speed[graph], "figures": figures[graph],
                     "profile_gates_pass": precision == "fp32" or verdict.passed,
                     "failures": [] if precision == "fp32" else verdict.failures()})
    return rows, bundle


def decide(table: list[dict], bounds: dict) -> dict[str, str]:
    """Per graph, the fastest row that passes its profile gates and the user's bounds."""
    choice = {}
    for graph in GRAPHS:
        rows = [r for r in table if r["graph"] == graph]
        for row in rows:
            row["passes"] = row["profile_gates_pass"] and _within(row, bounds.get(graph, {}))
        passing = [r for r in rows if r["passes"]]
        choice[graph] = min(passing, key=lambda r: r["ms"])["precision"] if passing else "fp32"
        for row in rows:
            row["chosen"] = row["precision"] == choice[graph]
    return choice


def _within(row: dict, bounds: dict) -> bool:
    figures = row["figures"]
    if "path_max_m" in bounds and figures.get("path_max_m", 0.0) > bounds["path_max_m"]:
        return False
    if "greedy_agreement_for_auto" in bounds:
        agreement = figures.get("trained_greedy_agreement", figures.get("greedy_agreement"))
        if agreement is None or agreement < bounds["greedy_agreement_for_auto"]:
            return False
    return True


def graph_speeds(bundle, target, warmup: int = 3, iters: int = 10) -> dict[str, float]:
    """ms per call of each graph alone; the decoder as prefill + DECODE_TOKENS x ms/token."""
    config = target.session_config()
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
    """The table auto decided from, for stderr (or stdout without --json)."""
    header = f"{'graph':<10} {'precision':<9} {'ms':>9}  {'path max m':>10} {'agreement':>9}  verdict"
    lines = ["precision auto: per graph, the fastest that passes (" + ", ".join(
        f"{g}: {', '.join(f'{k} {v:g}' for k, v in b.items())}" for g, b in table["bounds"].items()) + ")", header]
    for r in table["rows"]:
        f = r["figures"]
        agreement = f.get("trained_greedy_agreement", f.get("greedy_agreement"))
        path = f.get("path_max_m")
        verdict = ("CHOSEN" if r["chosen"] else "pass") if r["passes"] else "fails: " + "; ".join(
            r["failures"] or ["user bound"])
        lines.append(f"{r['graph']:<10} {r['precision']:<9} {r['ms']:9.2f}  "
                     f"{'-' if path is None else f'{path:10.4f}':>10} {'-' if agreement is None else f'{agreement:9.3f}':>9}  {verdict}")
    return "\n".join(lines)
