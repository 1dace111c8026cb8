"""The parity runs: the same seeded feeds through the torch model and through the bundle.

onnxruntime is driven by the embedded runtime's own pieces (preprocessing, sessions, the language
runner), so parity covers the code a car runs, not a test double of it. Commentary is compared
with stop tokens disabled, so every sample contributes exactly `tokens` greedy steps.
"""

from __future__ import annotations

import numpy as np
import torch

from rtvla_edge.core.config import StudentConfig, to_dict
from rtvla_edge.core.profiles import Tolerance
from rtvla_edge.core.scenes import scene_feeds
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import Bundle
from rtvla_edge.runtime.preprocess import Preprocessor
from rtvla_edge.runtime.session import SessionConfig, open_graph
from rtvla_edge.validate.compare import ParityReport, compare, compare_tokens

PARITY_TOKENS = 32
# Parity is checked, not timed, so its sessions do not spin: a spinning worker waits for its peers
# by burning the core they need, which on a shared machine (another job on one of two cores)
# turns every parallel section into a wait for a descheduled thread.
PARITY_SESSIONS = SessionConfig(spin=False)


def driving_feed(bundle: Bundle, samples: int, images) -> dict[str, np.ndarray]:
    """Raw frames -> the runtime's preprocessing, as the bundle's manifest describes it (what a car
    runs) -> one batch of driving inputs."""
    preprocess = Preprocessor(bundle.config["preprocess"])
    camera = bundle.manifest["camera"]
    feeds = list(scene_feeds(samples, (camera["height"], camera["width"]), images))
    return {
        "image": np.concatenate([preprocess(f["frame"]).copy() for f in feeds]),
        "speed": np.stack([f["speed"] for f in feeds]),
        "target_points": np.stack([f["target_points"] for f in feeds]),
    }


def manifest_mismatches(config, bundle: Bundle) -> list[str]:
    """The manifest's preprocessing and camera against the checkpoint config's, field by field."""
    found = []
    for section, expected, actual in (("preprocess", to_dict(config.preprocess), bundle.config["preprocess"]),
                                      ("camera", to_dict(config.camera), bundle.manifest["camera"])):
        for key in sorted(set(expected) | set(actual)):
            if expected.get(key) != actual.get(key):
                found.append(f"manifest {section}.{key} is {actual.get(key)!r}, the checkpoint's config says "
                             f"{expected.get(key)!r}")
    return found


def bundle_parity(loaded, bundle: Bundle, tol: Tolerance, samples: int, images=None,
                  tokens: int = PARITY_TOKENS, session_config: SessionConfig = PARITY_SESSIONS) -> ParityReport:
    """Parity of an opened bundle against the loaded checkpoint of either kind."""
    if isinstance(loaded.config, StudentConfig):
        return student_parity(loaded.model, bundle, tol, samples, images, tokens, session_config)
    return teacher_parity(loaded.model, bundle, tol, samples, images, tokens, session_config)


def student_parity(model, bundle: Bundle, tol: Tolerance, samples: int, images=None,
                   tokens: int = PARITY_TOKENS, session_config: SessionConfig = PARITY_SESSIONS) -> ParityReport:
    feed = driving_feed(bundle, samples, images)
    with torch.no_grad():
        expected = model(**{k: torch.from_numpy(v) for k, v in feed.items()})
    driving, _ = open_graph(bundle, "driving", session_config)
    names = [o.name for o in driving.get_outputs()]
    found = dict(zip(names, driving.run(names, feed)))
    outputs = [compare(name, expected[name].numpy(), found[name], tol, metres=name != "visual_tokens") for name in names]

    language = LanguageRunner(bundle, session_config)
    visual_tokens = expected["visual_tokens"]
    with torch.no_grad():
        latents = model.resampler(visual_tokens).numpy()
    outputs.append(compare("latents", latents, language.latents(visual_tokens.numpy()), tol))

    # A pruned vocabulary's contract: torch's full head with the argmax restricted to the kept ids.
    kept = None if language.vocab_ids is None else torch.from_numpy(language.vocab_ids)
    reference = model.explain(visual_tokens, tokens, return_logits=True, stop_ids=(), keep_ids=kept)
    # End to end, as a car runs it: the bundle's own visual tokens feed its language branch.
    commentary = language.generate(found["visual_tokens"], tokens, stop_ids=(), return_logits=True)
    name = "greedy tokens (onnxruntime vs torch" + (", argmax over the kept ids)" if kept is not None else ")")
    checks = {name: compare_tokens(reference.tokens.numpy(), commentary.tokens)}
    agree = _agreeing_steps(reference.tokens.numpy(), commentary.tokens)
    reference_logits = reference.step_logits if kept is None else reference.step_logits[..., kept]
    outputs.append(compare("logits", reference_logits[:, :agree].numpy(), commentary.step_logits[:, :agree], tol))
    vocab = None
    if kept is not None:
        from rtvla_edge.validate.vocab_contract import outside_steps

        vocab = {"size": len(kept), "ids_sha256": language.vocab.sha256,
                 "unrestricted_argmax": outside_steps(reference.step_logits.numpy(), language.vocab_ids)}

    # KV-cached decoding against full recomputation, both in onnxruntime: step t's logits must be
    # those of a fresh prefill of [latents; prompt; tokens < t].
    ort_latents = language.latents(found["visual_tokens"])
    recomputed = np.stack([language.logits_without_cache(ort_latents, commentary.tokens[:, :t])
                           for t in range(commentary.tokens.shape[1])], axis=1)
    outputs.append(compare("logits (KV cache vs recompute)", recomputed, commentary.step_logits, tol))
    checks["greedy tokens (KV cache vs recompute)"] = compare_tokens(language.token_ids(recomputed.argmax(-1)),
                                                                     commentary.tokens)
    return ParityReport("fp32", tol, samples, outputs, checks, inputs="synthetic" if images is None else "image-folder",
                        vocab=vocab)


def _agreeing_steps(a: np.ndarray, b: np.ndarray) -> int:
    """Steps before the first token mismatch: logits after it belong to different sequences."""
    mismatch = np.nonzero((a != b).any(axis=0))[0]
    return int(mismatch[0]) + 1 if mismatch.size else a.shape[1]


def teacher_parity(model, bundle: Bundle, tol: Tolerance, samples: int, images=None,
                   tokens: int = PARITY_TOKENS, session_config: SessionConfig = PARITY_SESSIONS) -> ParityReport:
    """The teacher's bundle, run by `TeacherRunner` as the profiling harness runs it, against the checkpoint.

    Every mode runs on one scene, so each side computes its vision prefix once and feeds it to
    every mode: the prefix graph's outputs are compared first, and the modes then start from
    exactly those (torch: its own prefix). Both are deterministic, so every comparison is the one a
    fresh prefix per mode would make, for one vision pass per side instead of three (torch) and
    five (onnxruntime): InternViT over two 448x448 tiles is the bulk of a true-size frame.

    What each check proves, and why its passes suffice (every pass is deterministic, so one run
    of a check is all it can show on these inputs; `samples` scenes widen the inputs, not the proof):
      prefix_embeds, query_embeds, ids   the prefix graph computes torch's embeddings, spells the
                                         speed and prompts as torch does: one pass per side
      path, speed_waypoints              the vision-only chain (prompt pass, query pass, heads)
      greedy tokens, logits              the KV-cached decoder follows torch's greedy trajectory for
                                         `tokens` steps: one stop-disabled explain per side
      ... after commentary               the waypoint pass after "{commentary} Waypoints:": the same
                                         two explains, no further pass
      ... (KV cache vs recompute)        the cache equals recomputation at every step: one pass over
                                         the whole sequence (`kv_cache_against_recompute`), not one
                                         per step as SimLingo as shipped runs
      commentary with stop ids           run only when a stop id occurs; otherwise it would repeat the
                                         stop-disabled runs exactly, and `report.skipped` says so
    """
    from rtvla_edge.runtime.teacher import TeacherRunner

    feed = driving_feed(bundle, samples, images)
    inputs = {k: torch.from_numpy(v) for k, v in feed.items()}
    runner = TeacherRunner(bundle, session_config)
    outputs, checks = [], {}

    # The prefix graph: embeddings to the tolerance, prompt ids exactly.
    with torch.no_grad():
        prefix = model.prefix_embeds(inputs["image"], inputs["target_points"])
        commentary_ids = model.prompt_ids(inputs["speed"], commentary=True)
        queries = model.query_embeds(samples)
    found = runner.prefix(**feed)
    outputs += [compare("prefix_embeds", prefix.numpy(), found["prefix_embeds"], tol),
                compare("query_embeds", queries.numpy(), found["query_embeds"], tol)]
    checks["commentary_ids (prefix graph vs torch)"] = compare_tokens(commentary_ids.numpy(), found["commentary_ids"])
    checks["driving_ids (prefix graph vs torch)"] = compare_tokens(
        model.prompt_ids(inputs["speed"], commentary=False).numpy(), found["driving_ids"])

    with torch.no_grad():
        expected = model(**inputs, prefix=prefix)
    driving = runner.driving_from_prefix(found)
    outputs += [compare(name, expected[name].numpy(), getattr(driving, name), tol, metres=True)
                for name in ("path", "speed_waypoints")]

    # Commentary with stop ids disabled, so every sample decodes exactly `tokens` steps: torch's
    # explain against the KV-cached bundle (tokens exactly, logits to the tolerance) and the waypoint
    # pass after "{commentary} Waypoints:".
    reference, reference_waypoints = model.explain(**inputs, max_new_tokens=tokens, use_cache=True, return_logits=True,
                                                   prefix=prefix, stop_ids=())
    cached = runner.explain_from_prefix(found, max_new_tokens=tokens, use_cache=True, stop_ids=(), return_logits=True,
                                        return_states=True)
    checks["greedy tokens (onnxruntime vs torch)"] = compare_tokens(reference.tokens.numpy(), cached.tokens)
    agree = _agreeing_steps(reference.tokens.numpy(), cached.tokens)
    outputs.append(compare("logits", reference.step_logits[:, :agree].numpy(), cached.step_logits[:, :agree], tol))
    outputs += [compare(f"{name} after commentary", reference_waypoints[name].numpy(), getattr(cached, name), tol,
                        metres=True) for name in ("path", "speed_waypoints")]
    outputs += kv_cache_against_recompute(runner, found, cached, tol)

    # The commentary as `explain` runs it, with the checkpoint's stop ids. Where none occurs among the
    # greedy tokens of either side, stopping changes nothing: greedy decoding is deterministic, so both
    # runs would repeat the ones above token for token. They are then not run, and the report says so.
    stop_ids = tuple(model.cfg.language.stop_ids)
    skipped = {}
    check = "commentary with stop ids (onnxruntime vs torch explain)"
    if any(np.isin(t, stop_ids).any() for t in (reference.tokens.numpy(), cached.tokens)):
        generation, waypoints = model.explain(**inputs, max_new_tokens=tokens, use_cache=True, prefix=prefix)
        explained = runner.explain_from_prefix(found, max_new_tokens=tokens, use_cache=True, stop_ids=stop_ids)
        checks[check] = compare_tokens(generation.tokens.numpy(), explained.tokens)
        outputs += [compare(f"{name} after commentary with stop ids", waypoints[name].numpy(), getattr(explained, name),
                            tol, metres=True) for name in ("path", "speed_waypoints")]
    else:
        skipped[check] = (f"no stop id {list(stop_ids)} among the {tokens} greedy tokens of either side: with "
                         f"stopping on, both runs are the stop-disabled runs above, token for token")
    return ParityReport("fp32", tol, samples, outputs, checks, inputs="synthetic" if images is None else "image-folder",
                        skipped=skipped)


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
