"""The RT-VLA student (paper Sec. 3.1): EVA-02 vision, a real-time driving branch, a language branch.

    image (B, H, W, 3) uint8 RGB ──normalise──> EVA-02 ──> V^S (B, N, Dv)
      V^S, speed, target points ──> driving LM ──> path (B, 20, 2), speed waypoints (B, 10, 2), Q^S
      V^S ──> Perceiver Resampler ──> a^k (B, k, Dd) ──prefix──> Qwen2-style decoder ──> commentary

The driving branch never waits for the language branch: they share only V^S, which is why the
bundle exports them as separate graphs.
"""

from __future__ import annotations

import torch
from torch import nn

from rtvla_edge.core.config import ResamplerConfig, StudentConfig
from rtvla_edge.core.errors import InputError
from rtvla_edge.models.decoder import Decoder, Generation, greedy_generate
from rtvla_edge.models.eva02 import Eva02
from rtvla_edge.models.layers import TransformerStack, attend, init_small_normal


class MLP(nn.Module):
    """Linear-GELU-Linear: the state encoders (speed, target points) and the waypoint heads."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class DrivingBranch(nn.Module):
    """[proj(V^S); e_s; e_tp(2); q^m; q^p(20); q^w(10)] -> LLaMA-style stack -> waypoint heads."""

    def __init__(self, cfg: StudentConfig):
        super().__init__()
        d = cfg.driving
        hidden = d.transformer.hidden
        self.num_queries, self.num_path, self.num_speed = d.num_queries, d.num_path, d.num_speed
        self.visual_proj = nn.Linear(cfg.vision.width, hidden)
        self.speed_encoder = MLP(1, d.state_mlp_hidden, hidden)
        self.target_point_encoder = MLP(2, d.state_mlp_hidden, hidden)
        self.queries = nn.Parameter(torch.randn(1, d.num_queries, hidden) * 0.02)
        self.path_queries = nn.Parameter(torch.randn(1, d.num_path, hidden) * 0.02)
        self.speed_queries = nn.Parameter(torch.randn(1, d.num_speed, hidden) * 0.02)
        self.transformer = TransformerStack(d.transformer)
        self.path_head = MLP(hidden, d.head_hidden, 2)
        self.speed_head = MLP(hidden, d.head_hidden, 2)

    def forward(self, visual_tokens, speed, target_points):
        """visual_tokens (B, N, Dv); speed (B, 1) m/s; target_points (B, 2, 2) m, ego frame."""
        b = visual_tokens.shape[0]
        tokens = torch.cat([
            self.visual_proj(visual_tokens),  # (B, N, D)
            self.speed_encoder(speed)[:, None],  # (B, 1, D)
            self.target_point_encoder(target_points),  # (B, 2, D)
            self.queries.expand(b, -1, -1),
            self.path_queries.expand(b, -1, -1),
            self.speed_queries.expand(b, -1, -1),
        ], dim=1)  # (B, L, D)
        length = tokens.shape[1]
        mask = torch.ones(b, length, dtype=torch.int64, device=tokens.device)
        positions = torch.arange(length, device=tokens.device).expand(b, length)
        hidden, _ = self.transformer(tokens, mask, positions)
        query_out = hidden[:, -(self.num_queries + self.num_path + self.num_speed):]  # Q^S (B, M, D)
        path_steps = self.path_head(query_out[:, self.num_queries:self.num_queries + self.num_path])
        speed_steps = self.speed_head(query_out[:, self.num_queries + self.num_path:])
        # As SimLingo: the heads predict steps; waypoints are their running sums from the ego origin.
        return path_steps.cumsum(dim=1), speed_steps.cumsum(dim=1), query_out


class PerceiverAttention(nn.Module):
    """Latents attend to [media; latents] (Flamingo), with separate LayerNorms for each."""

    def __init__(self, dim: int, cfg: ResamplerConfig):
        super().__init__()
        inner = cfg.heads * cfg.dim_head
        self.heads = cfg.heads
        self.norm_media = nn.LayerNorm(dim)
        self.norm_latents = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_kv = nn.Linear(dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, dim, bias=False)

    def forward(self, media, latents):
        b, k, _ = latents.shape
        media, latents = self.norm_media(media), self.norm_latents(latents)
        q = self.to_q(latents).view(b, k, self.heads, -1).transpose(1, 2)  # (B, h, k, dh)
        kv = self.to_kv(torch.cat([media, latents], dim=1))  # (B, N + k, 2 * inner)
        key, value = (t.view(b, -1, self.heads, q.shape[-1]).transpose(1, 2) for t in kv.chunk(2, dim=-1))
        return self.to_out(attend(q, key, value).transpose(1, 2).reshape(b, k, -1))


class PerceiverResampler(nn.Module):
    """V^S (B, N, Dv) -> k latents a^k (B, k, decoder width)."""

    def __init__(self, cfg: ResamplerConfig, dim: int, out_dim: int):
        super().__init__()
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, dim) * 0.02)
        self.layers = nn.ModuleList(
            nn.ModuleDict({
                "attn": PerceiverAttention(dim, cfg),
                "ff": nn.Sequential(
                    nn.LayerNorm(dim),
                    nn.Linear(dim, dim * cfg.ffn_mult, bias=False),
                    nn.GELU(),
                    nn.Linear(dim * cfg.ffn_mult, dim, bias=False),
                ),
            })
            for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(dim)
        self.proj = nn.Linear(dim, out_dim)

    def forward(self, media):
        x = self.latents.expand(media.shape[0], -1, -1)  # (B, k, Dv)
        for layer in self.layers:
            x = x + layer["attn"](media, x)
            x = x + layer["ff"](x)
        return self.proj(self.norm(x))


class RTVLAStudent(nn.Module):
    def __init__(self, cfg: StudentConfig):
        super().__init__()
        self.cfg = cfg
        self.vision = Eva02(cfg.vision, cfg.grid_hw)
        self.driving = DrivingBranch(cfg)
        self.resampler = PerceiverResampler(cfg.resampler, cfg.vision.width, cfg.decoder.transformer.hidden)
        self.decoder = Decoder(cfg.decoder)
        self.register_buffer("pixel_mean", torch.tensor(cfg.preprocess.mean).view(1, 3, 1, 1) * 255, persistent=False)
        self.register_buffer("pixel_std", torch.tensor(cfg.preprocess.std).view(1, 3, 1, 1) * 255, persistent=False)
        self.apply(init_small_normal)

    def normalize(self, image: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) RGB at the model resolution -> float (B, 3, H, W), ImageNet-normalised.

        In the model (and so in the graph) because it is cheap, fuses, and lets the camera path hand
        over 1 byte per channel instead of 4.
        """
        expected = tuple(self.cfg.preprocess.resize_hw)
        if image.ndim != 4 or tuple(image.shape[1:3]) != expected or image.shape[3] != 3:
            raise InputError(f"image: expected (B, {expected[0]}, {expected[1]}, 3) uint8 RGB, found {tuple(image.shape)}")
        x = image.permute(0, 3, 1, 2).to(torch.float32)
        return (x - self.pixel_mean) / self.pixel_std

    def forward(self, image, speed, target_points) -> dict[str, torch.Tensor]:
        """The real-time branch. Also returns V^S and Q^S, which distillation and the language branch need."""
        visual_tokens = self.vision(self.normalize(image))  # V^S (B, N, Dv)
        path, speed_waypoints, query_outputs = self.driving(visual_tokens, speed, target_points)
        return {"path": path, "speed_waypoints": speed_waypoints, "visual_tokens": visual_tokens,
                "query_outputs": query_outputs}

    def explain(self, visual_tokens: torch.Tensor, max_new_tokens: int | None = None, use_cache: bool = True,
                return_logits: bool = False, stop_ids: tuple[int, ...] | None = None,
                keep_ids: torch.Tensor | None = None) -> Generation:
        """Greedy commentary for V^S: [a^k; prompt] as prefix, then up to max_new_tokens tokens
        (stop_ids: the config's by default; () runs all max_new_tokens steps; keep_ids: argmax
        over a pruned vocabulary's ids only)."""
        language = self.cfg.language
        latents = self.resampler(visual_tokens)  # (B, k, Dd)
        prompt = torch.tensor(language.prompt_ids, dtype=torch.int64).expand(visual_tokens.shape[0], -1)
        return greedy_generate(self.decoder, latents, prompt, max_new_tokens or language.max_new_tokens,
                               language.stop_ids if stop_ids is None else stop_ids, use_cache=use_cache,
                               return_logits=return_logits, keep_ids=keep_ids)

    def example_inputs(self, batch: int = 1, seed: int = 0) -> dict[str, torch.Tensor]:
        """Valid random driving inputs (uint8 image, speed in [0, 15) m/s, target points ahead)."""
        gen = torch.Generator().manual_seed(seed)
        h, w = self.cfg.preprocess.resize_hw
        device = self.pixel_mean.device
        return {
            "image": torch.randint(0, 256, (batch, h, w, 3), generator=gen, dtype=torch.uint8).to(device),
            "speed": (torch.rand(batch, 1, generator=gen) * 15).to(device),
            "target_points": (torch.rand(batch, 2, 2, generator=gen) * torch.tensor([30.0, 10.0]) - torch.tensor([0.0, 5.0])).to(device),
        }
