"""Tiny reference models made in-process (transformers, the SimLingo layout) and student profiles
whose decoder matches them, for the import tests."""

from __future__ import annotations

from pathlib import Path

import torch

STUDENT_BASE = """
name = "{name}"
[model]
kind = "student"
[model.preprocess]
resize_hw = [28, 56]
[model.vision]
width = 32
depth = 1
heads = 2
[model.driving]
num_queries = 2
state_mlp_hidden = 16
head_hidden = 16
[model.driving.transformer]
hidden = 32
layers = 1
heads = 2
kv_heads = 1
ffn = 64
[model.resampler]
num_latents = 4
depth = 1
heads = 2
dim_head = 8
[model.decoder]
vocab_size = {vocab}
tie_embeddings = {tie}
[model.decoder.transformer]
hidden = {hidden}
layers = {layers}
heads = {heads}
kv_heads = {kv_heads}
ffn = {ffn}
rope_theta = {theta}
norm_eps = {eps}
qkv_bias = {bias}
{language}
[tolerances.fp32]
atol = 1e-4
rtol = 1e-3
"""


def widen(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """transformers' 0.02 init makes every layer a near-identity and greedy a repeated token; draw the
    matrices at 1.5/sqrt(fan_in) so that logits and tokens depend on every layer."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            if p.ndim == 2:
                p.copy_(torch.randn(p.shape, generator=gen) * 1.5 / p.shape[1] ** 0.5)
            else:  # norms and biases: off their 1 / 0 init, so a dropped or misplaced one shows
                p.add_(0.1 * torch.randn(p.shape, generator=gen))
    return model.eval()


def student_profile(path: Path, config, name: str = "tiny-student", **overrides) -> Path:
    """A tiny student profile whose decoder is exactly transformers' `config`."""
    rope = getattr(config, "rope_parameters", None) or {}
    values = dict(name=name, vocab=config.vocab_size, tie=str(bool(config.tie_word_embeddings)).lower(),
                  hidden=config.hidden_size, layers=config.num_hidden_layers, heads=config.num_attention_heads,
                  kv_heads=config.num_key_value_heads, ffn=config.intermediate_size,
                  theta=float(rope.get("rope_theta", getattr(config, "rope_theta", 10000.0))),
                  eps=config.rms_norm_eps,
                  bias=str(config.model_type == "qwen2" or bool(getattr(config, "attention_bias", False))).lower())
    values["language"] = "[model.language]\nprompt_ids = [1, 2, 3]\nstop_ids = [0]"
    values.update(overrides)
    path.write_text(STUDENT_BASE.format(**values))
    return path


def hf_greedy(model, prompt: torch.Tensor, steps: int) -> torch.Tensor:
    """Greedy by full recomputation with a transformers model (no generation config: nothing is
    suppressed as an eos)."""
    ids = prompt
    with torch.no_grad():
        for _ in range(steps):
            ids = torch.cat([ids, model(ids).logits[:, -1].argmax(-1, keepdim=True)], dim=1)
    return ids[:, prompt.shape[1]:]
