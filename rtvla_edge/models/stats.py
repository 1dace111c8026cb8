"""Size and cost of an architecture: parameters and GFLOPs, computed, never typed into a profile.

Everything is measured on a model built on the meta device: shapes without storage, so the real
938M-parameter SimLingo teacher is counted in a fraction of a second and no memory. FLOPs come from
`torch.utils.flop_counter.FlopCounterMode`, which counts matmul-like ops (mm, bmm, addmm, conv,
scaled-dot-product attention) at 2*M*N*K and ignores elementwise work (norms, activations, RoPE).
"""

from __future__ import annotations

from rtvla_edge.core.config import ModelConfig, StudentConfig, to_dict


# Driving inputs that a model turns into Python values (see _gflops), per config kind.
_VALUE_INPUTS = {"teacher": ("speed",)}


def count_parameters(model) -> int:
    """Distinct parameters of `model` (a tied weight counts once); works on the meta device."""
    return sum(p.numel() for p in model.parameters())


def frame_gflops(config: ModelConfig) -> dict[str, float]:
    """GFLOPs of one driving frame and of one generated token, for the architecture `config` describes.

    - `driving`: the real-time forward `model(**model.example_inputs())` at batch 1.
    - `decode_token`: one step of the language decoder on one token with no past (batch 1),
      including the LM head over the whole vocabulary; a longer past adds only the attention
      score/value products, which are small next to the projections and the head.
    """
    return _gflops(meta_model(config), config)


def model_stats(config: ModelConfig) -> dict:
    """Parameters and GFLOPs from one meta-device build: {"parameters", "driving", "decode_token"}."""
    model = meta_model(config)
    return {"parameters": count_parameters(model), **_gflops(model, config)}


def meta_model(config: ModelConfig):
    """The architecture built on the meta device (no storage, no random init)."""
    import torch

    from rtvla_edge.models import build_model

    with torch.device("meta"):
        return build_model(config)


def language_decoder(model, config: ModelConfig):
    """The model's Qwen2-style decoder: `model.decoder` for the student, `model.llm` for the teacher."""
    return model.decoder if isinstance(config, StudentConfig) else model.llm


def _gflops(model, config: ModelConfig) -> dict[str, float]:
    import torch

    # Inputs go to the meta device, except those the model reads as values: the teacher writes
    # the ego speed into its prompt as text token ids ("Current speed: 5.3 m/s."), which needs real
    # numbers (`.item()` is impossible on meta). Those stay real CPU tensors; the embedding of the
    # ids they become is meta again, so no real compute happens. example_inputs runs outside any
    # device context because it seeds a CPU generator.
    keep_real = _VALUE_INPUTS.get(config.kind, ())
    inputs = {k: v if k in keep_real else v.to("meta")
              for k, v in model.example_inputs(batch=1, seed=0).items()}
    token = torch.zeros(1, 1, dtype=torch.int64, device="meta")
    return {
        "driving": _count(lambda: model(**inputs)) / 1e9,
        "decode_token": _count(lambda: language_decoder(model, config)(input_ids=token)) / 1e9,
    }


def _count(fn) -> int:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        fn()
    return counter.get_total_flops()


def profile_summaries(names: list[str] | None = None) -> list[dict]:
    """One row per profile (default: every built-in): name, kind, parameters, GFLOPs, description."""
    from rtvla_edge.core.profiles import builtin_profile_names, load_profile

    rows = []
    for name in names if names is not None else builtin_profile_names():
        profile = load_profile(name)
        stats = model_stats(profile.config)
        rows.append({
            "name": profile.name,
            "kind": profile.config.kind,
            "parameters": stats["parameters"],
            "driving_gflops": stats["driving"],
            "decode_gflops": stats["decode_token"],
            "description": profile.description,
        })
    return rows


def describe(loaded) -> dict:
    """What `rtvla-edge info` prints about a `LoadedCheckpoint`: plain data (JSON-ready), the
    architecture summarised and in full."""
    return {
        "path": str(loaded.path),
        "source_format": loaded.source_format,
        "kind": loaded.config.kind,
        "parameters": count_parameters(loaded.model),
        "architecture": architecture_summary(loaded.config),
        "metadata": loaded.metadata,
        "tokenizer": loaded.tokenizer_json is not None,
        "config": to_dict(loaded.config),
    }


def architecture_summary(config: ModelConfig) -> dict[str, str]:
    """One line per branch: the numbers a reader checks first."""
    h, w = config.preprocess.resize_hw

    def stack(t) -> str:
        return f"{t.layers} layers, {t.hidden} wide, {t.heads} heads ({t.kv_heads} KV), FFN {t.ffn}"

    if config.kind == "student":
        v, d, r, dec = config.vision, config.driving, config.resampler, config.decoder
        return {
            "vision": f"EVA-02 {v.width} wide, {v.depth} deep, {v.heads} heads, patch {v.patch_size}, "
                      f"input {h}x{w} ({config.grid_hw[0] * config.grid_hw[1]} tokens)",
            "driving": f"{stack(d.transformer)}; {d.num_queries} queries, {d.num_path} path + "
                       f"{d.num_speed} speed waypoints",
            "resampler": f"{r.num_latents} latents, depth {r.depth}, {r.heads} heads x {r.dim_head}",
            "decoder": f"{stack(dec.transformer)}; vocab {dec.vocab_size}, "
                       f"{'tied' if dec.tie_embeddings else 'untied'} head",
        }
    v, llm = config.vision, config.llm
    return {
        "vision": f"InternViT {v.width} wide, {v.depth} deep, {v.heads} heads, patch {v.patch_size}, "
                  f"{config.num_tiles} tiles of {v.image_size} (input {h}x{w})",
        "llm": f"{stack(llm.transformer)}; vocab {llm.vocab_size}, "
               f"{'tied' if llm.tie_embeddings else 'untied'} head",
        "driving": f"{config.num_path} path + {config.num_speed} speed waypoints",
    }
