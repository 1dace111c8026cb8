"""InternViT, the vision tower of InternVL2 (InternViT-300M-448px in SimLingo's InternVL2-1B).

A plain pre-norm ViT: 14x14 patches, a cls token, absolute position embeddings, LayerNorm, fused
qkv with bias, GELU MLP and per-channel layer scale. Parameter names are InternVL's
(`embeddings.patch_embedding`, `encoder.layers.N.attn.qkv`, `ls1`, ...), so a real
`vision_model.*` state dict loads by stripping its prefix. Attention is written out with
`layers.attend`, so the exported graph is plain MatMul/Softmax.
"""

from __future__ import annotations

import torch
from torch import nn

from rtvla_edge.core.config import InternVitConfig
from rtvla_edge.models.layers import attend


class VisionEmbeddings(nn.Module):
    def __init__(self, cfg: InternVitConfig):
        super().__init__()
        self.num_patches = (cfg.image_size // cfg.patch_size) ** 2
        self.patch_embedding = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.class_embedding = nn.Parameter(torch.randn(1, 1, cfg.width) * 0.02)
        self.position_embedding = nn.Parameter(torch.randn(1, 1 + self.num_patches, cfg.width) * 0.02)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """pixels (B, 3, S, S), normalised -> (B, 1 + N, D) with the cls token first."""
        patches = self.patch_embedding(pixels).flatten(2).transpose(1, 2)  # (B, N, D), row-major grid
        cls = self.class_embedding.expand(patches.shape[0], -1, -1)  # (B, 1, D)
        return torch.cat([cls, patches], dim=1) + self.position_embedding  # (B, 1 + N, D)


class VisionAttention(nn.Module):
    def __init__(self, cfg: InternVitConfig):
        super().__init__()
        self.heads = cfg.heads
        self.qkv = nn.Linear(cfg.width, 3 * cfg.width, bias=True)
        self.proj = nn.Linear(cfg.width, cfg.width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        # InternVL's split order: the 3*D output is (q|k|v) x heads x head_dim.
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)  # (3, B, h, N, hd)
        q, k, v = qkv.unbind(0)
        out = attend(q, k, v)  # (B, h, N, hd), no mask: every token sees every token
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class VisionMLP(nn.Module):
    def __init__(self, cfg: InternVitConfig):
        super().__init__()
        self.fc1 = nn.Linear(cfg.width, cfg.ffn)
        self.act = nn.GELU()  # exact (erf) GELU, InternViT's `hidden_act = "gelu"`
        self.fc2 = nn.Linear(cfg.ffn, cfg.width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class VisionBlock(nn.Module):
    """Pre-norm block with layer scale: x + ls1 * attn(norm1(x)), then x + ls2 * mlp(norm2(x))."""

    def __init__(self, cfg: InternVitConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)
        self.attn = VisionAttention(cfg)
        self.ls1 = nn.Parameter(torch.ones(cfg.width))  # InternViT-300M's initializer_factor is 1.0
        self.norm2 = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)
        self.mlp = VisionMLP(cfg)
        self.ls2 = nn.Parameter(torch.ones(cfg.width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1 * self.attn(self.norm1(x))
        return x + self.ls2 * self.mlp(self.norm2(x))


class VisionEncoder(nn.Module):
    def __init__(self, cfg: InternVitConfig):
        super().__init__()
        self.layers = nn.ModuleList(VisionBlock(cfg) for _ in range(cfg.depth))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x)
        return x


class InternViT(nn.Module):
    """Normalised square tiles (B, 3, S, S) -> patch tokens (B, N, D), cls dropped as InternVL does.

    InternVL uses the last layer's output directly: there is no final norm to apply.
    """

    def __init__(self, cfg: InternVitConfig):
        super().__init__()
        self.cfg = cfg
        self.embeddings = VisionEmbeddings(cfg)
        self.encoder = VisionEncoder(cfg)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = self.encoder(self.embeddings(pixels))  # (B, 1 + N, D)
        return x[:, 1:]  # (B, N, D)
