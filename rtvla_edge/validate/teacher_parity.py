"""The teacher's parity: torch's references first, then the bundle, run by `TeacherRunner` as the
profiling harness runs it, against them.

Two phases, so that the caller may drop the torch model between them (`parity_runs.bundle_parity`,
release_model): the true-size teacher's weights are then held once at a time, never in torch and
onnxruntime together.

Every mode runs on one scene, so each side computes its vision prefix once and feeds it to every
mode: the prefix graph's outputs are compared first, and the modes then start from exactly those
(torch: its own prefix). Both are deterministic, so every comparison is the one a fresh prefix per
mode would make, for one vision pass per side instead of three (torch) and five (onnxruntime):
InternViT over two 448x448 tiles is the bulk of a true-size frame.

What each check proves, and why its passes suffice (every pass is deterministic, so one run of a
check is all it can show on these inputs; `samples` scenes widen the inputs, not the proof):
  prefix_embeds, query_embeds, ids   the prefix graph computes torch's embeddings and spells the
                                     speed and prompts as torch does: one pass per side
  path, speed_waypoints              the vision-only chain (prompt pass, query pass, heads)
  greedy tokens, logits              the KV-cached decoder follows torch's greedy trajectory for
                                     `tokens` steps: one stop-disabled explain per side
  ... after commentary               the waypoint pass after "{commentary} Waypoints:": the same two
                                     explains, no further pass
  ... (KV cache vs recompute)        the cache equals recomputation at every step: one pass over the
                                     whole sequence (`kv_cache_against_recompute`), not one per step
                                     as SimLingo as shipped runs
  commentary with stop ids           explain as a user runs it; a side whose greedy tokens hold no
                                     stop id would decode exactly its stop-disabled run, so that run
                                     stands for it and `report.reused` says so
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rtvla_edge.core.profiles import Tolerance
from rtvla_edge.runtime.manifest import Bundle
from rtvla_edge.runtime.session import SessionConfig
from rtvla_edge.validate.compare import ParityReport, agreeing_steps, compare, compare_tokens

WAYPOINTS = ("path", "speed_waypoints")
STOP_CHECK = "commentary with stop ids (onnxruntime vs torch explain)"


@dataclass
class TeacherReferences:
    """torch's side of every check, as numpy arrays, for one batch of scenes (`feed`)."""

    feed: dict[str, np.ndarray]
    prefix: dict[str, np.ndarray]  # prefix_embeds, query_embeds, commentary_ids, driving_ids
    driving: dict[str, np.ndarray]  # vision-only path, speed_waypoints
    tokens: np.ndarray  # (B, tokens): the stop-disabled explain's greedy ids
    step_logits: np.ndarray
    after_commentary: dict[str, np.ndarray]  # its waypoints after "{commentary} Waypoints:"
    stop_ids: tuple[int, ...]
    stopped: tuple[np.ndarray, dict[str, np.ndarray]] | None  # explain with stop ids; None: `tokens` hold none


def teacher_references(model, feed: dict[str, np.ndarray], tokens: int) -> TeacherReferences:
    inputs = {k: torch.from_numpy(v) for k, v in feed.items()}
    with torch.no_grad():
        prefix = model.prefix_embeds(inputs["image"], inputs["target_points"])
        prefix_outputs = {"prefix_embeds": prefix.numpy(), "query_embeds": model.query_embeds(len(feed["speed"])).numpy(),
                          "commentary_ids": model.prompt_ids(inputs["speed"], commentary=True).numpy(),
                          "driving_ids": model.prompt_ids(inputs["speed"], commentary=False).numpy()}
        driving = {k: v.numpy() for k, v in model(**inputs, prefix=prefix).items()}
    generation, after = model.explain(**inputs, max_new_tokens=tokens, use_cache=True, return_logits=True,
                                      prefix=prefix, stop_ids=())
    stop_ids = tuple(model.cfg.language.stop_ids)
    stopped = None
    if np.isin(generation.tokens.numpy(), stop_ids).any():
        with_stops, waypoints = model.explain(**inputs, max_new_tokens=tokens, use_cache=True, prefix=prefix)
        stopped = (with_stops.tokens.numpy(), {k: v.numpy() for k, v in waypoints.items()})
    return TeacherReferences(feed, prefix_outputs, {k: driving[k] for k in WAYPOINTS}, generation.tokens.numpy(),
                             generation.step_logits.numpy(), {k: after[k].numpy() for k in WAYPOINTS}, stop_ids, stopped)


def teacher_parity(ref: TeacherReferences, bundle: Bundle, tol: Tolerance, images=None,
                   session_config: SessionConfig = SessionConfig(spin=False)) -> ParityReport:
    """The bundle's every mode against torch's references (see the module docstring)."""
    from rtvla_edge.runtime.teacher import TeacherRunner

    runner = TeacherRunner(bundle, session_config)
    found = runner.prefix(**ref.feed)
    outputs = [compare(name, ref.prefix[name], found[name], tol) for name in ("prefix_embeds", "query_embeds")]
    checks = {f"{name} (prefix graph vs torch)": compare_tokens(ref.prefix[name], found[name])
              for name in ("commentary_ids", "driving_ids")}
    driving = runner.driving_from_prefix(found)
    outputs += [compare(name, ref.driving[name], getattr(driving, name), tol, metres=True) for name in WAYPOINTS]

    cached = runner.explain_from_prefix(found, max_new_tokens=ref.tokens.shape[1], use_cache=True, stop_ids=(),
                                        return_logits=True, return_states=True)
    checks["greedy tokens (onnxruntime vs torch)"] = compare_tokens(ref.tokens, cached.tokens)
    agree = agreeing_steps(ref.tokens, cached.tokens)
    outputs.append(compare("logits", ref.step_logits[:, :agree], cached.step_logits[:, :agree], tol))
    outputs += [compare(f"{name} after commentary", ref.after_commentary[name], getattr(cached, name), tol, metres=True)
                for name in WAYPOINTS]
    outputs += kv_cache_against_recompute(runner, found, cached, tol)

    reused = {}
    torch_stopped = ref.stopped or (ref.tokens, ref.after_commentary)
    if ref.stopped is None:
        reused["torch explain with stop ids"] = _stands_for(ref.stop_ids, ref.tokens.shape[1])
    if np.isin(cached.tokens, ref.stop_ids).any():
        explained = runner.explain_from_prefix(found, max_new_tokens=ref.tokens.shape[1], use_cache=True,
                                               stop_ids=ref.stop_ids)
        ours = (explained.tokens, {name: getattr(explained, name) for name in WAYPOINTS})
    else:
        ours = (cached.tokens, {name: getattr(cached, name) for name in WAYPOINTS})
        reused["onnxruntime explain with stop ids"] = _stands_for(ref.stop_ids, ref.tokens.shape[1])
    checks[STOP_CHECK] = compare_tokens(torch_stopped[0], ours[0])
    outputs += [compare(f"{name} after commentary with stop ids", torch_stopped[1][name], ours[1][name], tol,
                        metres=True) for name in WAYPOINTS]
    return ParityReport("fp32", tol, len(ref.feed["speed"]), outputs, checks,
                        inputs="synthetic" if images is None else "image-folder", reused=reused)


def _stands_for(stop_ids: tuple[int, ...], tokens: int) -> str:
    return (f"not run: no stop id {list(stop_ids)} among this side's {tokens} stop-disabled greedy tokens, so with "
            f"stopping on it decodes exactly that run, which stands for it")


def kv_cache_against_recompute(runner, prefix: dict, cached, tol: Tolerance) -> list:
    """The KV-cached commentary against recomputation, both in onnxruntime.

    SimLingo as shipped feeds the whole sequence again at every step; its last pass, over
    [prefix; prompt; tokens; " Waypoints:"; queries], sees everything the cached run built step by
    step. So that one pass (`TeacherRunner.recompute`) stands for all of them: equal keys and values
    at every layer and position, and an equal final hidden state at every step's position (the one
    the step's logits come from, through the same head), mean every step of the cache saw what a
    recompute would have. One pass instead of `tokens` passes over the sequence.
    """
    recomputed = runner.recompute(prefix, cached.tokens)
    first = prefix["prefix_embeds"].shape[1] + prefix["commentary_ids"].shape[1] - 1  # the prefill's last position
    steps = cached.tokens.shape[1]
    flat = lambda arrays: np.concatenate([a.reshape(-1) for a in arrays])  # noqa: E731
    return [
        compare("hidden states per step (KV cache vs recompute)", recomputed.text_hidden[:, first:first + steps],
                cached.states.step_hidden, tol),
        compare("keys and values, every layer and position (KV cache vs recompute)", flat(recomputed.cache),
                flat(cached.states.cache), tol),
        *[compare(f"{name} after commentary (KV cache vs recompute)", getattr(recomputed, name), getattr(cached, name),
                  tol, metres=True) for name in ("path", "speed_waypoints")],
    ]
