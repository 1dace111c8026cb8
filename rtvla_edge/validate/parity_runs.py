"""The parity runs: the same seeded feeds through the torch model and through the bundle.

onnxruntime is driven by the embedded runtime's own pieces (preprocessing, sessions, the language
runner), so parity covers the code a car runs, not a test double of it. Commentary is compared
with stop tokens disabled, so every sample contributes exactly `tokens` greedy steps.
"""

from __future__ import annotations

import numpy as np
import torch

from rtvla_edge.core.config import StudentConfig, to_dict
from rtvla_edge.core.memory import release_freed_memory
from rtvla_edge.core.profiles import Tolerance
from rtvla_edge.core.scenes import scene_feeds
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import Bundle
from rtvla_edge.runtime.preprocess import Preprocessor
from rtvla_edge.runtime.session import SessionConfig, open_graph
from rtvla_edge.validate.compare import ParityReport, agreeing_steps, compare, compare_tokens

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
                  tokens: int = PARITY_TOKENS, session_config: SessionConfig = PARITY_SESSIONS,
                  release_model: bool = False) -> ParityReport:
    """Parity of an opened bundle against the loaded checkpoint of either kind.

    release_model: a teacher's torch references are computed before any of its onnxruntime sessions
    opens; then `loaded.model` is dropped (the caller needs it no more), so the true-size teacher's
    3.8 GB of weights are held once at a time, in torch and then in onnxruntime, never both."""
    if isinstance(loaded.config, StudentConfig):
        return student_parity(loaded.model, bundle, tol, samples, images, tokens, session_config)
    from rtvla_edge.validate.teacher_parity import teacher_parity, teacher_references

    references = teacher_references(loaded.model, driving_feed(bundle, samples, images), tokens)
    if release_model:
        loaded.model = None
        release_freed_memory()
    return teacher_parity(references, bundle, tol, images, session_config)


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
    agree = agreeing_steps(reference.tokens.numpy(), commentary.tokens)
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


