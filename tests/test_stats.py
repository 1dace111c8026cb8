"""Parameters and GFLOPs are computed on the meta device and agree with real CPU builds."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from rtvla_edge.core.config import StudentConfig
from rtvla_edge.core.profiles import builtin_profile_names, load_profile
from rtvla_edge.models import build_model
from rtvla_edge.models.stats import count_parameters, frame_gflops, meta_model, model_stats, profile_summaries

TINY = ["rtvla-tiny", "simlingo-tiny"]


@pytest.mark.parametrize("name", TINY)
def test_meta_parameter_count_equals_real_build(name):
    config = load_profile(name).config
    real = build_model(config)
    expected = sum(p.numel() for p in real.parameters())
    meta = meta_model(config)
    assert next(meta.parameters()).device.type == "meta"
    assert count_parameters(meta) == expected
    assert count_parameters(real) == expected
    assert model_stats(config)["parameters"] == expected


@pytest.mark.parametrize("name", TINY)
def test_meta_flops_equal_real_cpu_flops(name):
    config = load_profile(name).config
    real = build_model(config)
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        real(**real.example_inputs(batch=1, seed=0))
    assert frame_gflops(config)["driving"] == pytest.approx(counter.get_total_flops() / 1e9, rel=0, abs=0)


@pytest.mark.parametrize("name", TINY)
def test_decode_token_flops_by_hand(name):
    """One token, no past: per layer q/k/v/o and SwiGLU projections, 2 tiny attention products, the head."""
    config = load_profile(name).config
    dec = config.decoder if isinstance(config, StudentConfig) else config.llm
    t = dec.transformer
    kv_width = t.kv_heads * t.head_dim
    per_layer = 2 * (t.hidden * t.hidden * 2 + t.hidden * kv_width * 2 + 3 * t.hidden * t.ffn)
    attention = 2 * 2 * t.heads * t.head_dim  # q.k and p.v for one query over one key
    head = 2 * t.hidden * dec.vocab_size
    expected = t.layers * (per_layer + attention) + head
    assert frame_gflops(config)["decode_token"] * 1e9 == pytest.approx(expected, rel=1e-12)


def test_flops_grow_with_the_profile():
    tiny, small = frame_gflops(load_profile("rtvla-tiny").config), frame_gflops(load_profile("rtvla-small").config)
    assert set(tiny) >= {"driving", "decode_token"}
    assert 0 < tiny["driving"] < small["driving"]
    assert 0 < tiny["decode_token"] < small["decode_token"]


def test_simlingo_at_true_size_on_meta():
    config = load_profile("simlingo").config
    stats = model_stats(config)
    # InternViT-300M + MLP projector + Qwen2-0.5B with its untied 151,655 x 896 head: ~0.94B.
    assert 0.90e9 < stats["parameters"] < 0.98e9
    # Two 448 tiles through a 300M ViT alone are > 1 TFLOP; the student is far below.
    student = model_stats(load_profile("rtvla-small").config)
    assert stats["driving"] > 1000 > 10 * student["driving"]
    assert stats["decode_token"] > student["decode_token"] > 0


def test_profile_summaries_cover_the_builtins():
    rows = profile_summaries()
    assert [r["name"] for r in rows] == builtin_profile_names()
    for row in rows:
        assert row["kind"] in ("student", "teacher")
        assert row["parameters"] > 0 and row["driving_gflops"] > 0 and row["decode_gflops"] > 0
        assert row["description"]
