import copy

import torch

from rtvla_edge.core.config import ResamplerConfig
from rtvla_edge.core.errors import InputError
from rtvla_edge.models.student import PerceiverResampler
import pytest


def test_forward_shapes_and_dtypes(tiny_student):
    cfg = tiny_student.cfg
    inputs = tiny_student.example_inputs(batch=3)
    with torch.no_grad():
        out = tiny_student(**inputs)
    n_tokens = cfg.grid_hw[0] * cfg.grid_hw[1]
    m = cfg.driving.num_queries + cfg.driving.num_path + cfg.driving.num_speed
    assert out["path"].shape == (3, 20, 2)
    assert out["speed_waypoints"].shape == (3, 10, 2)
    assert out["visual_tokens"].shape == (3, n_tokens, cfg.vision.width)
    assert out["query_outputs"].shape == (3, m, cfg.driving.transformer.hidden)
    assert all(v.dtype == torch.float32 for v in out.values())
    assert all(torch.isfinite(v).all() for v in out.values())


def test_waypoints_are_cumulative_sums_of_head_steps(tiny_student):
    inputs = tiny_student.example_inputs(batch=1)
    with torch.no_grad():
        out = tiny_student(**inputs)
        d = tiny_student.driving
        q = out["query_outputs"]
        steps = d.path_head(q[:, d.num_queries:d.num_queries + d.num_path])
    torch.testing.assert_close(out["path"], steps.cumsum(1))
    torch.testing.assert_close(out["path"][:, 0], steps[:, 0])


def test_batch_rows_are_independent(tiny_student):
    inputs = tiny_student.example_inputs(batch=2)
    with torch.no_grad():
        both = tiny_student(**inputs)
        first = tiny_student(**{k: v[:1] for k, v in inputs.items()})
    torch.testing.assert_close(both["path"][:1], first["path"], atol=1e-5, rtol=1e-5)


def test_wrong_image_size_is_a_typed_error(tiny_student):
    bad = torch.zeros(1, 10, 10, 3, dtype=torch.uint8)
    with pytest.raises(InputError, match=r"expected \(B, 56, 112, 3\) uint8 RGB, found \(1, 10, 10, 3\)"):
        tiny_student(bad, torch.zeros(1, 1), torch.zeros(1, 2, 2))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kv_cached_generation_equals_recomputation(tiny_student, dtype):
    """Same greedy tokens with and without the KV cache; logits to 1e-5 in float64, where rounding
    cannot hide an algorithmic difference (fp32 logits of this wide random decoder reach ~30, so
    their last bits differ at ~1e-4 between two summation orders)."""
    model = copy.deepcopy(tiny_student).to(dtype)
    with torch.no_grad():
        tokens = tiny_student(**tiny_student.example_inputs(batch=2))["visual_tokens"].to(dtype)
    cached = model.explain(tokens, 32, use_cache=True, return_logits=True)
    full = model.explain(tokens, 32, use_cache=False, return_logits=True)
    assert cached.tokens.shape[1] == 32
    assert len(set(cached.tokens[0].tolist())) > 8, "the random decoder collapsed to a few tokens"
    assert torch.equal(cached.tokens, full.tokens)
    if dtype == torch.float64:
        torch.testing.assert_close(cached.step_logits, full.step_logits, atol=1e-5, rtol=0)


def test_resampler_latents_see_media():
    torch.manual_seed(0)
    resampler = PerceiverResampler(ResamplerConfig(num_latents=4, depth=2, heads=2, dim_head=8), dim=16, out_dim=12)
    media = torch.randn(2, 7, 16)
    out = resampler(media)
    assert out.shape == (2, 4, 12)
    changed = resampler(media + torch.randn_like(media))
    assert (out - changed).abs().max() > 1e-3
