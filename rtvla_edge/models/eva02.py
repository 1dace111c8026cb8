"""EVA-02 vision encoder, parameter-compatible with timm's `Eva` under its `eva02_*` settings.

Parameter names are timm's (`patch_embed.proj`, `cls_token`, `pos_embed`, `blocks.N.attn.qkv`,
`blocks.N.attn.q_bias`, `blocks.N.mlp.fc1_g`, ...), so a timm EVA-02 state dict loads through the one
pure function `timm_eva02_state_dict`: it drops the classifier and resamples the absolute position
embedding from the pre-training grid to ours. Equivalence with timm's forward is checked in
`tests/models/test_eva02.py`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rtvla_edge.core.config import EvaConfig
from rtvla_edge.models.keymap import KeyMapping
from rtvla_edge.models.layers import attend


def apply_patch_rope(x: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
    """x (B, h, 1 + N, hd): rotate the N patch tokens; the cls token (index 0) stays as it is."""
    patches = x[:, :, 1:]
    return torch.cat([x[:, :, :1], patches * cos + rotate_interleaved(patches) * sin], dim=2)


def eva_rope_table(grid_hw: tuple[int, int], head_dim: int, ref_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """sin/cos (H*W, head_dim) for EVA-02's 2D RoPE, as timm's `RotaryEmbeddingCat(in_pixels=False)`.

    Per head: head_dim/4 frequency bands for the row coordinate and head_dim/4 for the column one,
    each value repeated twice to pair with the interleaved rotation:

        [ h*f0 h*f0 h*f1 h*f1 ... | w*f0 w*f0 w*f1 w*f1 ... ]      (h, w scaled to the ref grid)
    """
    bands = 1.0 / (10000.0 ** (torch.arange(head_dim // 4, dtype=torch.float32) / (head_dim // 4)))
    coords = [torch.arange(n, dtype=torch.float32) / n * ref for n, ref in zip(grid_hw, ref_hw)]
    grid = torch.stack(torch.meshgrid(coords, indexing="ij"), dim=-1)  # (H, W, 2)
    angles = (grid[..., None] * bands).reshape(grid_hw[0] * grid_hw[1], -1)  # (HW, 2 * bands)
    angles = angles.repeat_interleave(2, dim=-1)  # (HW, head_dim)
    return angles.sin(), angles.cos()


def rotate_interleaved(x: torch.Tensor) -> torch.Tensor:
    # [x0 x1 x2 x3 ...] -> [-x1 x0 -x3 x2 ...]: EVA's pairwise layout (LLaMA's is half-split).
    return torch.stack([-x[..., 1::2], x[..., ::2]], dim=-1).reshape(x.shape)


class PatchEmbed(nn.Module):
    def __init__(self, cfg: EvaConfig):
        super().__init__()
        self.proj = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, N, D)


class EvaAttention(nn.Module):
    def __init__(self, cfg: EvaConfig):
        super().__init__()
        self.heads = cfg.heads
        self.fused = cfg.qkv_fused
        if self.fused:
            # timm: one bias-free qkv matrix plus learned q and v biases (k has none).
            self.qkv = nn.Linear(cfg.width, 3 * cfg.width, bias=False)
            self.q_bias = nn.Parameter(torch.zeros(cfg.width))
            self.v_bias = nn.Parameter(torch.zeros(cfg.width))
        else:
            self.q_proj = nn.Linear(cfg.width, cfg.width)
            self.k_proj = nn.Linear(cfg.width, cfg.width, bias=False)
            self.v_proj = nn.Linear(cfg.width, cfg.width)
        self.proj = nn.Linear(cfg.width, cfg.width)

    def forward(self, x, sin, cos):
        b, n, d = x.shape
        if self.fused:
            bias = torch.cat([self.q_bias, torch.zeros_like(self.q_bias), self.v_bias])
            q, k, v = F.linear(x, self.qkv.weight, bias).view(b, n, 3, self.heads, -1).permute(2, 0, 3, 1, 4)
        else:
            q, k, v = (p(x).view(b, n, self.heads, -1).transpose(1, 2) for p in (self.q_proj, self.k_proj, self.v_proj))
        q, k = apply_patch_rope(q, sin, cos), apply_patch_rope(k, sin, cos)  # (B, h, 1 + N, hd)
        return self.proj(attend(q, k, v).transpose(1, 2).reshape(b, n, d))


class EvaSwiGLU(nn.Module):
    """SwiGLU MLP in both of timm's layouts: packed `fc1` (GluMlp, Tiny/Small) or `fc1_g`/`fc1_x` with a
    LayerNorm before `fc2` (SwiGLU with sub-LN, Base/Large)."""

    def __init__(self, cfg: EvaConfig):
        super().__init__()
        hidden = int(cfg.width * cfg.mlp_ratio)
        self.packed = not cfg.sub_ln
        if self.packed:
            self.fc1 = nn.Linear(cfg.width, 2 * hidden)
        else:
            self.fc1_g = nn.Linear(cfg.width, hidden)
            self.fc1_x = nn.Linear(cfg.width, hidden)
            self.norm = nn.LayerNorm(hidden, eps=cfg.norm_eps)
        self.fc2 = nn.Linear(hidden, cfg.width)

    def forward(self, x):
        if self.packed:
            gate, value = self.fc1(x).chunk(2, dim=-1)  # timm GluMlp(gate_last=False): act on the first half
            return self.fc2(F.silu(gate) * value)
        return self.fc2(self.norm(F.silu(self.fc1_g(x)) * self.fc1_x(x)))


class EvaBlock(nn.Module):
    def __init__(self, cfg: EvaConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)
        self.attn = EvaAttention(cfg)
        self.norm2 = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)
        self.mlp = EvaSwiGLU(cfg)

    def forward(self, x, sin, cos):
        x = x + self.attn(self.norm1(x), sin, cos)
        x = x + self.mlp(self.norm2(x))
        return x


class Eva02(nn.Module):
    """Normalised image (B, 3, H, W) -> patch tokens after the final LayerNorm (B, H/14 * W/14, D)."""

    def __init__(self, cfg: EvaConfig, grid_hw: tuple[int, int]):
        super().__init__()
        self.cfg, self.grid_hw = cfg, grid_hw
        self.patch_embed = PatchEmbed(cfg)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.width))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid_hw[0] * grid_hw[1], cfg.width))
        self.blocks = nn.ModuleList(EvaBlock(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)
        sin, cos = eva_rope_table(grid_hw, cfg.width // cfg.heads, cfg.ref_feat_shape)
        # A function of the (fixed) image size only, so a buffer is safe here; not in the state dict.
        self.register_buffer("rope_sin", sin, persistent=False)
        self.register_buffer("rope_cos", cos, persistent=False)

    def forward(self, x):
        x = self.patch_embed(x)  # (B, N, D)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.pos_embed  # (B, 1 + N, D)
        for block in self.blocks:
            x = block(x, self.rope_sin, self.rope_cos)
        return self.norm(x)[:, 1:]  # drop cls: the driving and language branches use patch tokens


def timm_eva02_state_dict(state_dict: dict[str, torch.Tensor], cfg: EvaConfig, grid_hw: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Map a timm `Eva` (eva02_*) state dict onto `Eva02`: a pure function, no model needed.

    - keys keep their names (the modules mirror timm's);
    - timm's average-pool variants keep their final LayerNorm as `fc_norm` (applied after pooling,
      with `norm` an Identity); we need per-token features, so `fc_norm` becomes our token `norm`;
    - the classifier (`head.*`) and timm's non-persistent RoPE/`k_bias` buffers are dropped;
    - `pos_embed` is resampled bicubically from the pre-training grid (e.g. 16 x 16 at 224 px) to
      `grid_hw`, the cls position kept, as timm's `resample_abs_pos_embed` does.
    """
    state_dict = dict(state_dict)
    if "norm.weight" not in state_dict and "fc_norm.weight" in state_dict:
        state_dict["norm.weight"] = state_dict.pop("fc_norm.weight")
        state_dict["norm.bias"] = state_dict.pop("fc_norm.bias")
    dropped = ("head.", "fc_norm.", "rope.")
    out = {k: v for k, v in state_dict.items() if not k.startswith(dropped) and not k.endswith(".k_bias")}
    pos = out.get("pos_embed")
    if pos is not None and pos.shape[1] != 1 + grid_hw[0] * grid_hw[1]:
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        side = int(round(patch_pos.shape[1] ** 0.5))
        patch_pos = patch_pos.reshape(1, side, side, cfg.width).permute(0, 3, 1, 2)  # (1, D, h, w)
        patch_pos = F.interpolate(patch_pos, size=grid_hw, mode="bicubic", align_corners=False, antialias=True)
        out["pos_embed"] = torch.cat([cls_pos, patch_pos.permute(0, 2, 3, 1).reshape(1, -1, cfg.width)], dim=1)
    return out


def timm_eva02_key_mapping(state_dict: dict[str, torch.Tensor], cfg: EvaConfig, grid_hw: tuple[int, int]) -> KeyMapping:
    """`timm_eva02_state_dict` with its accounting: which timm key each of ours came from, and why
    the others are dropped (a classifier head, timm's RoPE buffers, the zero k bias)."""
    mapped = timm_eva02_state_dict(state_dict, cfg, grid_hw)
    out = KeyMapping()
    for key, tensor in mapped.items():
        source = key
        if key.startswith("norm.") and key not in state_dict:
            source = "fc_norm." + key.removeprefix("norm.")
        if source in state_dict:
            out.put(key, tensor, source)
        else:
            out.unmatched.append(key)
    reasons = {"head.": "classifier head (the student uses patch tokens)", "rope.": "RoPE table, recomputed for our grid",
               "fc_norm.": "pooled-feature norm (the token norm is used)"}
    used = {s for sources in out.sources.values() for s in sources}
    for key in state_dict:
        if key in used:
            continue
        reason = next((r for prefix, r in reasons.items() if key.startswith(prefix)), None)
        if reason is None and key.endswith(".k_bias"):
            reason = "timm's fixed zero k bias"
        if reason is None:
            out.unmatched.append(key)
        else:
            out.drop(key, reason)
    return out
