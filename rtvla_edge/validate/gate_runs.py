"""The gate runs: the fp32 checkpoint (torch) and a reduced-precision bundle on the same feeds.

Driven by the embedded runtime's own pieces (preprocessing, sessions, the language runner), as
parity is, so the gates judge the code a car runs. The language branch is judged on the torch
model's own visual tokens, so a driving-graph error is not counted twice.
"""

from __future__ import annotations

import numpy as np
import torch

from rtvla_edge.core.profiles import METRICS
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import Bundle
from rtvla_edge.runtime.session import SessionConfig, open_graph
from rtvla_edge.validate.gates import (GateCheck, GateReport, divergence_margins, forced_agreement,
                                      greedy_agreement, judge, token_cosine,
                                      waypoint_errors)
from rtvla_edge.validate.parity_runs import PARITY_TOKENS, driving_feed


def driving_figures(expected: dict, found: dict) -> dict:
    path, speed = waypoint_errors(expected["path"], found["path"]), waypoint_errors(
        expected["speed_waypoints"], found["speed_waypoints"])
    cosine = token_cosine(expected["visual_tokens"], found["visual_tokens"])
    return {"path_max_m": path["max_m"], "path_p99_m": path["p99_m"], "speed_max_m": speed["max_m"],
            "speed_p99_m": speed["p99_m"], "visual_cosine_min": cosine["min"], "visual_cosine_mean": cosine["mean"]}


def teacher_forced_logits(language: LanguageRunner, latents: np.ndarray, tokens: np.ndarray) -> np.ndarray:
    """(B, T, V) logits of the bundle's decoder when it is fed the reference's tokens: step t sees
    [latents; prompt; tokens[:, :t]] through the KV cache, exactly as greedy decoding would.
    A pruned-vocabulary bundle reads positions and its V is the kept ids (`language.graph_ids`)."""
    tokens = language.graph_ids(tokens, "reference tokens")
    kv = language.kv
    batch = latents.shape[0]
    kv.reserve(batch, latents.shape[1] + len(language.prompt_ids) + tokens.shape[1])
    outputs, cache = kv.step(language.prompt(batch), latents, kv.empty_cache(batch))
    logits = [outputs["logits"]]
    for t in range(1, tokens.shape[1]):
        outputs, cache = kv.step(tokens[:, t - 1:t], kv.no_embeds(batch), cache)
        logits.append(outputs["logits"])
    return np.stack(logits, axis=1)


def language_figures(reference_tokens: np.ndarray, reference_logits: np.ndarray, greedy_tokens: np.ndarray,
                     forced_logits: np.ndarray, clear_margin: float) -> dict:
    forced = forced_agreement(reference_logits, forced_logits, clear_margin)
    return {"greedy_agreement": greedy_agreement(reference_tokens, greedy_tokens),
            "greedy_divergence_margins": divergence_margins(reference_tokens, reference_logits, greedy_tokens),
            "forced_agreement": forced["agreement"], "forced_counted": forced["counted"],
            "forced_positions": forced["positions"], "forced_all_positions": forced["all_positions_agreement"],
            "median_margin": forced["median_margin"], "clear_margin": clear_margin,
            "tokens": int(reference_tokens.shape[1])}


def student_figures(model, bundle: Bundle, samples: int, images=None, tokens: int = PARITY_TOKENS,
                    clear_margin: float = 0.0, session_config: SessionConfig = SessionConfig()) -> dict:
    """graph -> figures: driving (metres, cosine), resampler (cosine), decoder (token agreement)."""
    feed = driving_feed(bundle, samples, images)  # preprocessed as the manifest says, as the runtime does
    with torch.no_grad():
        expected = {k: v.numpy() for k, v in model(**{k: torch.from_numpy(v) for k, v in feed.items()}).items()}
    driving, _ = open_graph(bundle, "driving", session_config)
    names = [o.name for o in driving.get_outputs()]
    found = dict(zip(names, driving.run(names, feed)))
    figures = {"driving": driving_figures(expected, found)}

    language = LanguageRunner(bundle, session_config)
    visual = torch.from_numpy(expected["visual_tokens"])
    with torch.no_grad():
        reference_latents = model.resampler(visual).numpy()
    latents = language.latents(expected["visual_tokens"])
    figures["resampler"] = {"latents_cosine_min": token_cosine(reference_latents, latents)["min"]}

    # A pruned-vocabulary bundle is judged against its contract: the fp32 head restricted to its ids.
    kept = None if language.vocab_ids is None else torch.from_numpy(language.vocab_ids)
    reference = model.explain(visual, tokens, return_logits=True, stop_ids=(), keep_ids=kept)
    ref_logits = reference.step_logits if kept is None else reference.step_logits[..., kept]
    ref_tokens, ref_logits = reference.tokens.numpy(), ref_logits.numpy()
    greedy = language.generate(expected["visual_tokens"], tokens, stop_ids=())
    forced = teacher_forced_logits(language, latents, ref_tokens)
    figures["decoder"] = language_figures(ref_tokens, ref_logits, greedy.tokens, forced, clear_margin)
    return figures


def run_gates(model, bundle: Bundle, per_graph: dict[str, str], limits: dict[str, dict], *, samples: int,
              images, tokens: int, decoder_judge=None, source: str, overrides: dict | None = None,
              progress=lambda m: None) -> GateReport:
    """The gates of each graph's precision on `bundle`, against `model` (the fp32 checkpoint's);
    `overrides` (graph -> bounds the user set) tighten the limits, the stricter of the two winning.

    decoder_judge: the trained-decoder judge of a reduced decoder's recipe, called as
    `decoder_judge(precision, tokens=, clear_margin=, progress=) -> (figures, note or None)`
    (`rtvla_edge.quantize.judge.trained_decoder_figures`: the recipe belongs to the precision
    passes, so it is handed in); None: not run, and the report says so."""
    decoder_limits = limits["decoder"]
    figures = student_figures(model, bundle, samples, images, tokens,
                              clear_margin=decoder_limits.get("clear_margin", 0.0))
    notes = []
    if per_graph["decoder"] == "fp32":
        notes.append("trained-decoder judge not needed: the decoder is fp32 (held to fp32 parity at export)")
    elif decoder_judge is not None:
        found, note = decoder_judge(per_graph["decoder"], tokens=tokens,
                                    clear_margin=decoder_limits.get("trained_clear_margin", 1.0), progress=progress)
        figures["decoder"].update(found)
        notes += [note] if note else []
    else:
        notes.append("trained-decoder judge (SmolLM2-135M) not run: switched off by the caller")
    checks: list[GateCheck] = []
    for graph, precision in per_graph.items():
        graph_limits = {m: v for m, v in limits[graph].items() if m in METRICS and METRICS[m][0] == graph}
        # SmolLM2 sits on a 4-bit grid already: its int4 agreement is reported, not gated; an fp32
        # decoder (auto may keep one) was proven by fp32 parity and is not re-judged.
        if precision in ("int4", "fp32"):
            graph_limits = {m: v for m, v in graph_limits.items() if not m.startswith("trained_")}
        for metric, bound in (overrides or {}).get(graph, {}).items():
            if metric == "greedy_agreement_for_auto":  # the trained judge's where it ran, else the bundle's own
                metric = "trained_greedy_agreement" if "trained_greedy_agreement" in figures["decoder"] else "greedy_agreement"
            stricter = min if METRICS[metric][1] == "max" else max
            graph_limits[metric] = stricter(graph_limits.get(metric, bound), bound)
        missing = sorted(m for m in graph_limits if m not in figures.get(graph, {}))
        notes += [f"{graph}: {m} has a limit but was not measured (see the notes above)" for m in missing]
        checks += judge(precision, samples, {graph: figures.get(graph, {})}, graph_limits).checks
    bundle_precision = "+".join(sorted(set(per_graph.values())))
    return GateReport(bundle_precision, samples, checks, figures, source, notes)
