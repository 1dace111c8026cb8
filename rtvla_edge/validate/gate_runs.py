"""The gate runs: the fp32 checkpoint (torch) and a reduced-precision bundle on the same feeds.

Driven by the embedded runtime's own pieces (preprocessing, sessions, the language runner), as
parity is, so the gates judge the code a car runs. The language branch is judged on the torch
model's own visual tokens, so a driving-graph error is not counted twice.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from rtvla_edge.core.errors import PrecisionError
from rtvla_edge.core.profiles import METRICS
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import Bundle
from rtvla_edge.runtime.session import SessionConfig, open_graph
from rtvla_edge.validate.gates import (BUNDLE, CANNOT_JUDGE, GateCheck, GateReport, NextTokenFigures,
                                       divergence_margins, driving_figures, greedy_agreement, judge, token_cosine)
from rtvla_edge.validate.held_out import HeldOutText
from rtvla_edge.validate.parity_runs import PARITY_TOKENS, driving_feed

LANGUAGE_METRICS = ("ppl_ratio", "kl_mean", "kl_p99", "same_top1", "greedy_agreement")
TARGET_GRAPHS = ("driving", "resampler")  # what a target's gates judge (target_gates); the decoder stays on onnxruntime
FP32_PROVEN = "fp32: the exported graph, proven by fp32 parity at export"
_CHUNK = 64  # reference rows made at once: 64 x 151,655 fp32 logits are 39 MB


def language_trained(metadata: dict) -> bool:
    """Whether the checkpoint's language decoder holds trained weights (its provenance): `init` writes
    trained=False; an import records which parts it seeded; a checkpoint without our metadata (training
    code, a Lightning file) is taken as trained, as its owner would."""
    record = metadata.get("import")
    if isinstance(record, dict) and "decoder" in record.get("imported", []) + record.get("kept_from_into", []):
        return "decoder" not in record.get("seeded", [])
    return metadata.get("trained") is not False


def teacher_forced_figures(kv, prefill_ids: np.ndarray, prefill_embeds: np.ndarray, targets: np.ndarray,
                           reference_rows) -> dict:
    """The field's next-token figures of a KV-cached decoder graph fed [prefill; targets[:-1]] one id a
    step, against `reference_rows(start, count)`: the fp32 logits predicting targets[start:start + count]
    (batch 1; `targets` are what the graph reads: positions in a pruned vocabulary)."""
    stats = NextTokenFigures()
    kv.reserve(1, prefill_embeds.shape[1] + prefill_ids.shape[1] + len(targets))
    outputs, cache = kv.step(prefill_ids, prefill_embeds, kv.empty_cache(1))
    rows, start = [outputs["logits"]], 0  # the prefill predicts targets[0]; feeding targets[i - 1], targets[i]
    for i in range(1, len(targets) + 1):
        if len(rows) == _CHUNK or i == len(targets):
            stats.add(reference_rows(start, len(rows)), np.concatenate(rows), targets[start:start + len(rows)])
            start, rows = start + len(rows), []
        if i < len(targets):
            outputs, cache = kv.step(targets[i - 1:i][None], kv.no_embeds(1), cache)
            rows.append(outputs["logits"])
    return stats.figures()


def held_out_figures(model, language: LanguageRunner, visual: np.ndarray, text: HeldOutText) -> tuple[dict, str | None]:
    """Teacher-forced over the held-out text, after [latents; prompt] of one scene: the field's
    figures (validate.gates.NextTokenFigures) of the bundle's resampler + decoder against the fp32
    model's, and a note of what was left out. A pruned vocabulary is judged against its contract:
    the fp32 head restricted to its ids, on the text's tokens that lie inside them."""
    tokenizer = language.tokenizer()
    if tokenizer is None:
        return {}, "held-out text not measured: the bundle ships no tokenizer to encode it with"
    prefix = language.num_latents + len(language.prompt_ids)
    ids = text.token_ids(lambda t: tokenizer.encode(t, add_special_tokens=False).ids,
                         language.max_positions - prefix, "the bundle's decoder")
    dropped = 0
    if language.vocab_ids is not None:
        inside = np.isin(ids, language.vocab_ids)
        dropped, ids = int((~inside).sum()), [i for i, keep in zip(ids, inside) if keep]
    ids = np.asarray(ids, np.int64)
    columns = None if language.vocab_ids is None else torch.from_numpy(language.vocab_ids)
    with torch.no_grad():
        visual_t = torch.from_numpy(visual)
        prompt_and_text = torch.from_numpy(np.concatenate([language.prompt_ids, ids]))[None]
        embeds = torch.cat([model.resampler(visual_t), model.decoder.embed_tokens(prompt_and_text)], dim=1)
        hidden, _ = model.decoder.hidden_states(embeds)
    # Row i of the reference predicts ids[i]: the hidden state at position prefix - 1 + i.
    hidden = hidden[0, prefix - 1: prefix - 1 + len(ids)]

    def reference_rows(start: int, count: int) -> np.ndarray:
        with torch.no_grad():
            logits = model.decoder.logits(hidden[start:start + count])
        return (logits if columns is None else logits[:, columns]).numpy()

    figures = teacher_forced_figures(language.kv, language.prompt(1), language.latents(visual),
                                     language.graph_ids(ids, "held-out text ids"), reference_rows)
    figures.update(text=text.source, text_sha256=text.sha256, text_tokens_dropped=dropped)
    note = (f"held-out text: {dropped} of its tokens lie outside the bundle's vocabulary and were left out"
            if dropped else None)
    return figures, note


def student_figures(model, bundle: Bundle, samples: int, images=None, tokens: int = PARITY_TOKENS,
                    text: HeldOutText | None = None,
                    session_config: SessionConfig = SessionConfig()) -> tuple[dict, list[str]]:
    """graph -> figures (driving: metres and relative, cosine; resampler: cosine; decoder: greedy
    agreement on the scenes and, with `text`, the held-out text's figures), and notes."""
    feed = driving_feed(bundle, samples, images)  # preprocessed as the manifest says, as the runtime does
    with torch.no_grad():
        expected = {k: v.numpy() for k, v in model(**{k: torch.from_numpy(v) for k, v in feed.items()}).items()}
    driving, _ = open_graph(bundle, "driving", session_config)
    names = [o.name for o in driving.get_outputs()]
    found = dict(zip(names, driving.run(names, feed)))
    figures, notes = {"driving": driving_figures(expected, found)}, []

    language = LanguageRunner(bundle, session_config)
    visual = torch.from_numpy(expected["visual_tokens"])
    with torch.no_grad():
        reference_latents = model.resampler(visual).numpy()
    figures["resampler"] = {"latents_cosine_min": token_cosine(reference_latents,
                                                               language.latents(expected["visual_tokens"]))["min"]}

    # A pruned-vocabulary bundle is judged against its contract: the fp32 head restricted to its ids.
    kept = None if language.vocab_ids is None else torch.from_numpy(language.vocab_ids)
    reference = model.explain(visual, tokens, return_logits=True, stop_ids=(), keep_ids=kept)
    ref_logits = (reference.step_logits if kept is None else reference.step_logits[..., kept]).numpy()
    ref_tokens = reference.tokens.numpy()
    greedy = language.generate(expected["visual_tokens"], tokens, stop_ids=()).tokens
    figures["decoder"] = {"greedy_agreement": greedy_agreement(ref_tokens, greedy),
                          "greedy_divergence_margins": divergence_margins(ref_tokens, ref_logits, greedy),
                          "greedy_tokens": int(ref_tokens.shape[1])}
    if text is not None:
        found_text, note = held_out_figures(model, language, expected["visual_tokens"][:1], text)
        figures["decoder"].update(found_text)
        notes += [note] if note else []
    return figures, notes


def target_gates(model, bundle: Bundle, target, per_graph: dict[str, str], precision_limits: dict, *, samples: int,
                 images, tokens: int, source: str, overrides: dict | None = None) -> GateReport:
    """The bundle run on `target` (runtime.targets.Target: a backend of its own, as OpenVINO at f32
    or at its bf16 hint), judged against `model` at fp32, its verdict under the target's name.

    An fp32 graph is held to the target's [gate] (its execution precision against fp32); a reduced
    graph to its precision's gates (`precision_limits[graph]`, as on onnxruntime: the deployed form
    must meet the quality target wherever it runs). The driving and resampler graphs are judged;
    the decoder runs where the target puts it (on onnxruntime, by plan, for the OpenVINO targets,
    where the bundle's own gates judged it) and its figures are reported. overrides: graph -> the
    user's bounds (auto's --max-path-error), the stricter of the two winning, as in run_gates."""
    limits = {}
    for graph in TARGET_GRAPHS:
        wanted = target.gate if per_graph[graph] == "fp32" else precision_limits[graph]
        if not any(METRICS[m][0] == graph for m in wanted):
            raise PrecisionError(f"target {target.name} ({target.source}) cannot judge the {per_graph[graph]} {graph} "
                                 f"graph: expected a [gate] with its metrics, found {sorted(target.gate) or 'none'}")
        limits.update(_limits(wanted, graph, (overrides or {}).get(graph, {})))
    config = dataclasses.replace(target.session_config(), spin=False, gating=True)
    figures, notes = student_figures(model, bundle, samples, images, tokens, session_config=config)
    fp32 = [graph for graph in TARGET_GRAPHS if per_graph[graph] == "fp32"]
    if fp32:
        notes.append(f"target {target.name} [gate] ({', '.join(fp32)}): {target.gate_reason}")
    reduced = [graph for graph in TARGET_GRAPHS if per_graph[graph] != "fp32"]
    if reduced:
        notes.append(f"{', '.join(reduced)}: the gates of {' and '.join(sorted({per_graph[g] for g in reduced}))} "
                     f"({source}), run on target {target.name}")
    return judge(target.name, samples, figures, limits, source=f"target {target.name} ({target.source})", notes=notes)


def run_gates(model, bundle: Bundle, per_graph: dict[str, str], limits: dict[str, dict], *, samples: int,
              images, tokens: int, text: HeldOutText, language_judgeable: bool, decoder_judge=None, source: str,
              overrides: dict | None = None, progress=lambda m: None,
              session_config: SessionConfig = SessionConfig()) -> GateReport:
    """The gates of each graph's precision on `bundle`, against `model` (the fp32 checkpoint's);
    `overrides` (graph -> bounds the user set) tighten the limits, the stricter of the two winning.

    language_judgeable: the checkpoint's decoder is trained (`language_trained`); otherwise its
    language figures are reported with `passed: None` (validate.gates.CANNOT_JUDGE).
    decoder_judge: the trained judges of a reduced decoder's recipe, called as
    `decoder_judge(precision, text=, tokens=, progress=) -> ({judge: figures}, notes)`, an empty
    figures dict for a judge that could not run (`rtvla_edge.quantize.judge.trained_decoder_figures`:
    the recipe belongs to the precision passes, so it is handed in); None: not run, and said so.
    An fp32 graph of a mixed bundle (auto may keep one) is proven by fp32 parity and not re-judged."""
    reduced = {graph for graph, precision in per_graph.items() if precision != "fp32"}  # fp32 ones: FP32_PROVEN
    figures, notes = student_figures(model, bundle, samples, images, tokens, text=text if "decoder" in reduced else None,
                                     session_config=session_config)
    judges = {}
    if "decoder" in reduced:
        if not language_judgeable:
            notes.append(f"decoder: {CANNOT_JUDGE} (its figures are reported; the recipe is judged on trained "
                         f"decoders where the judge runs)")
        if decoder_judge is None:
            notes.append("trained-decoder judge (SmolLM2-135M) not run: switched off by the caller")
        else:
            judges, judge_notes = decoder_judge(per_graph["decoder"], text=text, tokens=tokens, progress=progress)
            figures["judges"] = judges
            notes += judge_notes
    checks: list[GateCheck] = []
    for graph in sorted(reduced, key=list(per_graph).index):
        graph_limits = _limits(limits[graph], graph, (overrides or {}).get(graph, {}))
        missing = sorted(m for m in graph_limits if m not in figures.get(graph, {}))
        notes += [f"{graph}: {m} has a limit but was not measured (see the notes above)" for m in missing]
        judgeable = language_judgeable or graph != "decoder"
        checks += _checks(per_graph[graph], samples, graph, figures.get(graph, {}), graph_limits, BUNDLE, judgeable)
        if graph == "decoder":
            for label, found in judges.items():
                language_limits = {m: v for m, v in graph_limits.items() if m in LANGUAGE_METRICS}
                checks += _checks(per_graph[graph], samples, graph, found, language_limits, label, True)
    bundle_precision = "+".join(sorted(set(per_graph.values())))
    proven = {graph: FP32_PROVEN for graph, precision in per_graph.items() if precision == "fp32"}
    return GateReport(bundle_precision, samples, checks, figures, source, notes, proven)


def _limits(profile_limits: dict, graph: str, overrides: dict) -> dict:
    """The profile's limits of `graph`, tightened by the user's: the stricter of the two wins."""
    graph_limits = {m: v for m, v in profile_limits.items() if METRICS[m][0] == graph}
    for metric, bound in overrides.items():
        stricter = min if METRICS[metric][1] == "max" else max
        graph_limits[metric] = stricter(graph_limits.get(metric, bound), bound)
    return graph_limits


def _checks(precision: str, samples: int, graph: str, found: dict, graph_limits: dict, judged_on: str,
            judgeable: bool) -> list[GateCheck]:
    """A check per limit; a limit whose figure is missing is checked against None (it fails)."""
    values = {metric: found.get(metric) for metric in graph_limits}
    return judge(precision, samples, {graph: values}, graph_limits, judged_on=judged_on,
                 judgeable=lambda g, m: judgeable).checks
