"""Building blocks shared by the student and the teacher: RMSNorm, RoPE, GQA attention, SwiGLU.

Layers never import models. Parameter names inside a block follow Hugging Face's LLaMA/Qwen2
(`self_attn.q_proj`, `input_layernorm`, ...), but a Hugging Face state dict still needs three renames
to load (`model.embed_tokens` -> `embed_tokens`, `model.layers` -> `stack.layers`, `model.norm` ->
`stack.norm`) and a word on the tied head: `models/decoder_keys.py` does that, and maps GGUF too.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rtvla_edge.core.config import TransformerConfig


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def rope_cos_sin(position_ids: torch.Tensor, head_dim: int, theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables (B, T, head_dim) computed from `position_ids` (B, T).

    Computed in the forward pass, never cached at a trace length: an exported graph must serve any
    sequence length and any offset into the KV cache.
    """
    inv_freq = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=torch.float32, device=position_ids.device) / head_dim))
    freqs = position_ids.to(torch.float32)[..., None] * inv_freq  # (B, T, hd/2)
    emb = torch.cat([freqs, freqs], dim=-1)  # (B, T, hd)
    return emb.cos(), emb.sin()


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    # [x1 | x2] -> [-x2 | x1]: the LLaMA/Qwen2 ("half-split") layout, not EVA's interleaved one.
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([-x2, x1], dim=-1)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x (B, heads, T, hd); cos/sin (B, T, hd)."""
    return x * cos[:, None] + rotate_half(x) * sin[:, None]


def causal_mask(attention_mask: torch.Tensor, query_len: int, dtype: torch.dtype) -> torch.Tensor:
    """Additive mask (B, 1, T, S) from a 0/1 key mask (B, S) whose last T keys are the queries.

    A large finite negative rather than -inf, so a fully masked (padding) row gives a uniform
    softmax instead of NaN.
    """
    key_len = attention_mask.shape[1]
    query_pos = torch.arange(query_len, device=attention_mask.device) + (key_len - query_len)
    key_pos = torch.arange(key_len, device=attention_mask.device)
    allowed = (key_pos[None, :] <= query_pos[:, None])[None, None] & (attention_mask[:, None, None, :] > 0)
    zero = torch.zeros((), dtype=dtype, device=attention_mask.device)
    return torch.where(allowed, zero, torch.finfo(dtype).min)


class Attention(nn.Module):
    """Grouped-query self-attention with explicit KV tensors in and out (no cache objects)."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.heads, self.kv_heads, self.head_dim = cfg.heads, cfg.kv_heads, cfg.head_dim
        self.q_proj = nn.Linear(cfg.hidden, cfg.heads * cfg.head_dim, bias=cfg.qkv_bias)
        self.k_proj = nn.Linear(cfg.hidden, cfg.kv_heads * cfg.head_dim, bias=cfg.qkv_bias)
        self.v_proj = nn.Linear(cfg.hidden, cfg.kv_heads * cfg.head_dim, bias=cfg.qkv_bias)
        self.o_proj = nn.Linear(cfg.heads * cfg.head_dim, cfg.hidden, bias=False)

    def forward(self, x, cos, sin, mask, past_key=None, past_value=None):
        """Returns (output, key, value); key/value (B, kv_heads, past + T, hd) are the new cache."""
        b, t, _ = x.shape
        q = self.q_proj(x).view(b, t, self.heads, self.head_dim).transpose(1, 2)  # (B, h, T, hd)
        k = self.k_proj(x).view(b, t, self.kv_heads, self.head_dim).transpose(1, 2)  # (B, kvh, T, hd)
        v = self.v_proj(x).view(b, t, self.kv_heads, self.head_dim).transpose(1, 2)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        if past_key is not None:
            k = torch.cat([past_key, k], dim=2)
            v = torch.cat([past_value, v], dim=2)
        out = attend(q, _repeat_kv(k, self.heads), _repeat_kv(v, self.heads), mask)
        return self.o_proj(out.transpose(1, 2).reshape(b, t, -1)), k, v


def _repeat_kv(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, kv_heads, s, hd = x.shape
    if kv_heads == heads:
        return x
    return x[:, :, None].expand(b, kv_heads, heads // kv_heads, s, hd).reshape(b, heads, s, hd)


def attend(q, k, v, mask=None):
    """softmax(q k^T / sqrt(d) + mask) v, written out so the exported graph is plain MatMul/Softmax."""
    scores = q @ k.transpose(-2, -1) * (q.shape[-1] ** -0.5)  # (B, h, T, S)
    if mask is not None:
        scores = scores + mask
    return scores.softmax(dim=-1) @ v


class SwiGLU(nn.Module):
    def __init__(self, hidden: int, ffn: int):
        super().__init__()
        self.gate_proj = nn.Linear(hidden, ffn, bias=False)
        self.up_proj = nn.Linear(hidden, ffn, bias=False)
        self.down_proj = nn.Linear(ffn, hidden, bias=False)

    def forward(self, x):
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class DecoderBlock(nn.Module):
    """Pre-norm LLaMA/Qwen2 block."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.input_layernorm = RMSNorm(cfg.hidden, cfg.norm_eps)
        self.self_attn = Attention(cfg)
        self.post_attention_layernorm = RMSNorm(cfg.hidden, cfg.norm_eps)
        self.mlp = SwiGLU(cfg.hidden, cfg.ffn)

    def forward(self, x, cos, sin, mask, past_key=None, past_value=None):
        attn, key, value = self.self_attn(self.input_layernorm(x), cos, sin, mask, past_key, past_value)
        x = x + attn
        x = x + self.mlp(self.post_attention_layernorm(x))
        return x, key, value


class TransformerStack(nn.Module):
    """`layers` blocks and a final RMSNorm over input embeddings, with explicit per-layer KV."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.layers))
        self.norm = RMSNorm(cfg.hidden, cfg.norm_eps)

    def forward(self, x, attention_mask, position_ids, past_key_values=None):
        """x (B, T, D); attention_mask (B, past + T); position_ids (B, T);
        past_key_values: None or a list of (key, value) per layer. Returns (hidden, presents)."""
        cos, sin = rope_cos_sin(position_ids, self.cfg.head_dim, self.cfg.rope_theta)
        mask = causal_mask(attention_mask, x.shape[1], x.dtype)
        presents = []
        for i, layer in enumerate(self.layers):
            past_key, past_value = past_key_values[i] if past_key_values is not None else (None, None)
            x, key, value = layer(x, cos, sin, mask, past_key, past_value)
            presents.append((key, value))
        return self.norm(x), presents


def init_small_normal(module: nn.Module) -> None:
    """GPT-2 style init for `model.apply`: N(0, 0.02) weights, zero biases. Small enough that deep
    random stacks (the 24 + 24 layer teacher) keep activations and a 151,655-way softmax finite."""
    if isinstance(module, (nn.Linear, nn.Conv2d, nn.Embedding)):
        nn.init.normal_(module.weight, std=0.02)
        if getattr(module, "bias", None) is not None:
            nn.init.zeros_(module.bias)
