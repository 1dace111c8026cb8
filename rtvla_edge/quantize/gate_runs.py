"""The gate runs: the fp32 checkpoint (torch) and a reduced-precision bundle on the same feeds.

Driven by the embedded runtime's own pieces (preprocessing, sessions, the language runner), as
parity is, so the gates judge the code a car runs. The language branch is judged on the torch
model's own visual tokens, so a driving-graph error is not counted twice.
"""

from __future__ import annotations

import numpy as np
import torch

from rtvla_edge.parity_runs import PARITY_TOKENS, driving_feed
from rtvla_edge.quantize.gates import (divergence_margins, forced_agreement, greedy_agreement, token_cosine,
                                      waypoint_errors)
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import Bundle
from rtvla_edge.runtime.session import SessionConfig, open_graph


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
