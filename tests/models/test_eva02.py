"""EVA-02 equivalence with timm's real `Eva`.

How equivalence is checked: timm's `Eva` is built with the `eva02_*` settings (patch 14, SwiGLU,
2D RoPE, ref grid 16x16; fused qkv for Tiny/Small, separate q/k/v + sub-LN for Base/Large) at a
tiny width, randomly initialised with non-zero biases; its state dict goes through
`timm_eva02_state_dict` into our `Eva02`, which must load it strictly and produce the same patch
tokens as timm's `forward_features` (cls dropped) to 1e-5.
"""

from __future__ import annotations

import pytest
import torch

from rtvla_edge.core.config import EvaConfig
from rtvla_edge.models.eva02 import Eva02, apply_patch_rope, eva_rope_table, timm_eva02_state_dict

from tests.models.timm_without_torchvision import import_timm_eva

Eva = import_timm_eva()
needs_timm = pytest.mark.skipif(Eva is None, reason="timm is not installed (pip install --no-deps timm)")

VARIANTS = {
    "tiny/small layout": EvaConfig(width=64, depth=2, heads=2, qkv_fused=True, sub_ln=False),
    "base/large layout": EvaConfig(width=64, depth=2, heads=2, qkv_fused=False, sub_ln=True),
}


def _timm_eva(cfg: EvaConfig, img_hw, global_pool="token"):
    torch.manual_seed(0)
    model = Eva(
        img_size=img_hw, patch_size=14, embed_dim=cfg.width, depth=cfg.depth, num_heads=cfg.heads,
        mlp_ratio=cfg.mlp_ratio, qkv_fused=cfg.qkv_fused, swiglu_mlp=True, scale_mlp=cfg.sub_ln,
        use_rot_pos_emb=True, ref_feat_shape=(16, 16), num_classes=10, global_pool=global_pool,
    ).eval()
    with torch.no_grad():  # timm zero-initialises biases and embeddings; make every parameter count
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return model


@needs_timm
@pytest.mark.parametrize("variant", VARIANTS)
def test_matches_timm_eva02_forward(variant):
    cfg = VARIANTS[variant]
    img_hw = (56, 112)  # a 4 x 8 grid: non-square, so a row/column swap in RoPE would show
    reference = _timm_eva(cfg, img_hw)
    ours = Eva02(cfg, grid_hw=(4, 8)).eval()
    ours.load_state_dict(timm_eva02_state_dict(reference.state_dict(), cfg, (4, 8)), strict=True)
    x = torch.randn(2, 3, *img_hw)
    with torch.no_grad():
        expected = reference.forward_features(x)[:, 1:]
        found = ours(x)
    torch.testing.assert_close(found, expected, atol=1e-5, rtol=1e-5)


@needs_timm
def test_mapping_resamples_pretraining_position_grid():
    cfg = VARIANTS["tiny/small layout"]
    pretrained = _timm_eva(cfg, (224, 224)).state_dict()  # 16 x 16 grid, as timm ships eva02_*_224
    mapped = timm_eva02_state_dict(pretrained, cfg, (4, 8))
    assert mapped["pos_embed"].shape == (1, 1 + 32, cfg.width)
    torch.testing.assert_close(mapped["pos_embed"][:, 0], pretrained["pos_embed"][:, 0])
    assert not any(k.startswith(("head.", "fc_norm.")) for k in mapped)
    Eva02(cfg, grid_hw=(4, 8)).load_state_dict(mapped, strict=True)


def test_rope_rotates_patch_tokens_only():
    sin, cos = eva_rope_table((4, 8), head_dim=32, ref_hw=(16, 16))
    x = torch.randn(2, 2, 33, 32)
    rotated = apply_patch_rope(x, sin, cos)
    assert torch.equal(rotated[:, :, 0], x[:, :, 0])  # cls untouched
    torch.testing.assert_close(rotated[:, :, 1], x[:, :, 1])  # patch (0, 0): angle 0
    assert (rotated[:, :, 2:] - x[:, :, 2:]).abs().amin(dim=-1).max() > 0  # every other patch moves
    torch.testing.assert_close(rotated.norm(dim=-1), x.norm(dim=-1))  # a rotation keeps lengths


@needs_timm
def test_average_pool_variant_final_norm_becomes_token_norm():
    cfg = VARIANTS["tiny/small layout"]
    reference = _timm_eva(cfg, (56, 112), global_pool="avg")
    sd = reference.state_dict()
    assert "fc_norm.weight" in sd and "norm.weight" not in sd
    mapped = timm_eva02_state_dict(sd, cfg, (4, 8))
    torch.testing.assert_close(mapped["norm.weight"], sd["fc_norm.weight"])
