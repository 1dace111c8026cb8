"""SimLingo (InternVL2-1B) at its real shape, with random weights: the teacher we profile against.

    uint8 (B, 448, 896, 3) -> two 448 tiles -> InternViT -> pixel shuffle 0.5 -> mlp1 -> 512 image tokens
    [image tokens; 2 target-point tokens; speed text; prompt; (commentary " Waypoints:")] -> Qwen2-0.5B
    30 learned queries after the text -> route / speed heads -> cumulative waypoints

Sequence layout of every pass through the LLM:

    prefix embeddings : [image embeds (tiles * tokens_per_tile); target-point tokens (2)]
    prompt token ids  : [speed text ("Current speed: 5.3 m/s."); prompt]
                        prompt = DRIVING_PROMPT_IDS ("Predict the waypoints.") in vision-only mode,
                                 cfg.language.prompt_ids ("What should the ego do next?") to explain
    commentary        : the greedy tokens, then WAYPOINTS_IDS (" Waypoints:"), explain only
    queries           : 20 path + 10 speed query embeddings; their hidden states feed the heads

Token ids are Qwen2's, hard-coded: the product never reads a tokenizer file to build a prompt.
"""

from __future__ import annotations

import torch
from torch import nn

from rtvla_edge.core.config import TeacherConfig
from rtvla_edge.core.errors import ConfigError, InputError
from rtvla_edge.models.decoder import Decoder, Generation, greedy_generate
from rtvla_edge.models.internvit import InternViT
from rtvla_edge.models.layers import init_small_normal

# Ids obtained once with tokenizers.Tokenizer.from_file("shared/data/qwen2-tokenizer.json").encode(text).ids
# Qwen2's pre-tokenizer splits digits into single tokens and a space before a digit into its own "Ġ".
SPEED_PREFIX_IDS = (5405, 4628, 25, 220)  # "Current", " speed", ":", " "
DIGIT_IDS = tuple(range(15, 25))  # "0" .. "9"
DOT_ID = 13  # "."
SPEED_SUFFIX_IDS = (296, 2687, 13)  # " m", "/s", "."
# "<|im_start|>user\nPredict the waypoints.<|im_end|>\n<|im_start|>assistant\n", the chat template
# of cfg.language.prompt_ids around SimLingo's driving-only question.
DRIVING_PROMPT_IDS = (151644, 872, 198, 53544, 279, 81286, 13, 151645, 198, 151644, 77091, 198)
WAYPOINTS_IDS = (12149, 7706, 25)  # " Way", "points", ":": SimLingo answers "{commentary} Waypoints:"


def speed_text_ids(speed: torch.Tensor, int_digits: int | None = None) -> torch.Tensor:
    """Ego speed (B, 1) or (B,) in m/s -> ids (B, 9 + int_digits) of "Current speed: X.Y m/s.".

    One decimal, rounded half to even. The integer part is zero-padded to `int_digits` (default:
    as many as the fastest sample needs), so a batch stays rectangular without a padding mask;
    a batch of one reads exactly as SimLingo's prompt.
    """
    tenths = torch.round(speed.reshape(-1).double() * 10).long()  # (B,)
    if not bool(torch.isfinite(speed).all()) or bool((tenths < 0).any()):
        raise InputError(f"speed: expected finite values >= 0 m/s, found {speed.reshape(-1).tolist()}")
    needed = len(str(int(tenths.max()) // 10))
    int_digits = needed if int_digits is None else int_digits
    if int_digits < needed:
        raise InputError(f"speed: {int_digits} integer digit(s) cannot show {int(tenths.max()) / 10} m/s")
    powers = 10 ** torch.arange(int_digits - 1, -1, -1, device=speed.device)  # most significant first
    digits = torch.cat([(tenths[:, None] // 10 // powers) % 10, tenths[:, None] % 10], dim=1)  # (B, int_digits + 1)
    digit_ids = torch.tensor(DIGIT_IDS, device=speed.device)[digits]
    b, dev = tenths.shape[0], speed.device
    return torch.cat([_batched(SPEED_PREFIX_IDS, b, dev), digit_ids[:, :-1], _batched((DOT_ID,), b, dev),
                      digit_ids[:, -1:], _batched(SPEED_SUFFIX_IDS, b, dev)], dim=1)


def _batched(ids: tuple[int, ...], batch: int, device: torch.device) -> torch.Tensor:
    return torch.tensor(ids, device=device).expand(batch, len(ids))  # (B, len(ids))


def pixel_shuffle(x: torch.Tensor, scale_factor: float = 0.5) -> torch.Tensor:
    """InternVL's `pixel_shuffle` (ps_version v2): (N, h, w, C) -> (N, h*s, w*s, C/s^2).

    The reshape/permute order is InternVL's, so token (i, j) holds the 2x2 block
    [x[2i, 2j], x[2i, 2j+1], x[2i+1, 2j], x[2i+1, 2j+1]] concatenated along channels.
    """
    n, w, h, c = x.shape  # InternVL's names; the grid is square so w/h only label the axes
    x = x.reshape(n, w, int(h * scale_factor), int(c / scale_factor))  # (N, w, h*s, C/s)
    x = x.permute(0, 2, 1, 3)  # (N, h*s, w, C/s)
    x = x.reshape(n, int(h * scale_factor), int(w * scale_factor), int(c / (scale_factor * scale_factor)))
    return x.permute(0, 2, 1, 3)  # v2 swaps the axes back: (N, w*s, h*s, C/s^2)


class PointEncoder(nn.Module):
    """SimLingo's `wp_encoder`: one LLM token per target point, 2 -> 256 -> 512 -> hidden."""

    def __init__(self, hidden: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2, 256), nn.ReLU(), nn.Linear(256, 512), nn.ReLU(), nn.Linear(512, hidden))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.mlp(points)  # (B, P, 2) -> (B, P, hidden)



class SimLingoTeacher(nn.Module):
    def __init__(self, cfg: TeacherConfig):
        super().__init__()
        self.cfg = cfg
        vis, hidden = cfg.vision, cfg.llm.transformer.hidden
        self.scale = round(1 / cfg.downsample_ratio)
        _check_config(cfg, self.scale)
        grid = vis.image_size // vis.patch_size
        self.tokens_per_tile = (grid // self.scale) ** 2

        self.register_buffer("pixel_mean", torch.tensor(cfg.preprocess.mean).view(1, 1, 1, 3), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(cfg.preprocess.std).view(1, 1, 1, 3), persistent=False)
        self.vision_model = InternViT(vis)
        in_dim = vis.width * self.scale**2
        # InternVL's projector: `mlp1.0` LayerNorm (torch's default eps, as InternVL), `mlp1.1`, `mlp1.3`.
        self.mlp1 = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden))
        self.wp_encoder = PointEncoder(hidden)
        self.llm = Decoder(cfg.llm)
        self.query_embeds_wps = nn.Parameter(torch.randn(1, cfg.num_path, hidden) * 0.02)
        self.query_embeds_speed = nn.Parameter(torch.randn(1, cfg.num_speed, hidden) * 0.02)
        # SimLingo's DrivingAdaptor (models/adaptors/adaptors.py, mlp_dim 256): SiLU, and no bias on the
        # last layer, so its released `adaptors.driving.route_head.{0,2,4}` / `speed_wps_head.{0,2}` load.
        self.route_head = nn.Sequential(
            nn.Linear(hidden, 512), nn.SiLU(), nn.Linear(512, 256), nn.SiLU(), nn.Linear(256, 2, bias=False)
        )
        self.speed_wps_head = nn.Sequential(nn.Linear(hidden, 256), nn.SiLU(), nn.Linear(256, 2, bias=False))
        self.apply(init_small_normal)

    @property
    def num_queries(self) -> int:
        return self.cfg.num_path + self.cfg.num_speed

    def image_embeds(self, image: torch.Tensor) -> torch.Tensor:
        """uint8 RGB (B, H, W, 3), already cropped and resized -> (B, num_tiles * tokens_per_tile, hidden)."""
        h, w = self.cfg.preprocess.resize_hw
        if image.dtype != torch.uint8 or image.dim() != 4 or tuple(image.shape[1:]) != (h, w, 3):
            raise InputError(
                f"image: expected uint8 (B, {h}, {w}, 3) RGB, found {image.dtype} {tuple(image.shape)}"
            )
        b, tiles, size = image.shape[0], self.cfg.num_tiles, self.cfg.vision.image_size
        x = (image.float() / 255 - self.pixel_mean) / self.pixel_std  # (B, H, W, 3)
        # Cut along the width into tiles, left to right, and run them as one batch of B * tiles.
        x = x.reshape(b, size, tiles, size, 3).permute(0, 2, 4, 1, 3).reshape(b * tiles, 3, size, size)
        patches = self.vision_model(x)  # (B * tiles, N, D)
        grid = size // self.cfg.vision.patch_size
        shuffled = pixel_shuffle(patches.reshape(b * tiles, grid, grid, -1), self.cfg.downsample_ratio)
        tokens = self.mlp1(shuffled.reshape(b * tiles, self.tokens_per_tile, -1))  # (B * tiles, tpt, hidden)
        return tokens.reshape(b, tiles * self.tokens_per_tile, -1)  # (B, tiles * tpt, hidden)

    def prefix_embeds(self, image: torch.Tensor, target_points: torch.Tensor) -> torch.Tensor:
        """[image embeds; target-point tokens] (B, tiles * tpt + 2, hidden)."""
        return torch.cat([self.image_embeds(image), self.wp_encoder(target_points)], dim=1)

    def prompt_ids(self, speed: torch.Tensor, commentary: bool) -> torch.Tensor:
        """[speed text; driving or commentary prompt] (B, T) token ids."""
        speed_ids = speed_text_ids(speed)
        prompt = self.cfg.language.prompt_ids if commentary else DRIVING_PROMPT_IDS
        return torch.cat([speed_ids, _batched(prompt, speed_ids.shape[0], speed_ids.device)], dim=1)

    def query_embeds(self, batch: int) -> torch.Tensor:
        queries = torch.cat([self.query_embeds_wps, self.query_embeds_speed], dim=1)  # (1, 30, hidden)
        return queries.expand(batch, -1, -1)

    def waypoints(self, query_hidden: torch.Tensor) -> dict[str, torch.Tensor]:
        """Query hidden states (B, 30, hidden) -> path (B, 20, 2) and speed waypoints (B, 10, 2), in metres.

        The heads predict steps between consecutive waypoints; the waypoints are their running sums.
        """
        path_q, speed_q = query_hidden.split([self.cfg.num_path, self.cfg.num_speed], dim=1)
        return {
            "path": torch.cumsum(self.route_head(path_q), dim=1),
            "speed_waypoints": torch.cumsum(self.speed_wps_head(speed_q), dim=1),
        }

    def forward(self, image: torch.Tensor, speed: torch.Tensor, target_points: torch.Tensor,
                prefix: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Vision-only mode: one pass over [prefix; speed text; driving prompt; queries].

        prefix: `prefix_embeds(image, target_points)` when the caller has it already (parity runs
        every mode on one scene, and the vision encoder is most of a frame's cost).
        """
        prefix = self.prefix_embeds(image, target_points) if prefix is None else prefix
        ids = self.prompt_ids(speed, commentary=False)
        x = torch.cat([prefix, self.llm.embed_tokens(ids), self.query_embeds(ids.shape[0])], dim=1)  # (B, S, hidden)
        hidden, _ = self.llm.hidden_states(x)
        return self.waypoints(hidden[:, -self.num_queries:])

    @torch.no_grad()
    def explain(self, image: torch.Tensor, speed: torch.Tensor, target_points: torch.Tensor,
                max_new_tokens: int, use_cache: bool, return_logits: bool = False,
                prefix: torch.Tensor | None = None,
                stop_ids: tuple[int, ...] | None = None) -> tuple[Generation, dict[str, torch.Tensor]]:
        """Greedy commentary, then the waypoint pass after "{commentary} Waypoints:".

        use_cache=False is SimLingo as shipped: every step and the waypoint pass re-run the whole
        sequence. use_cache=True decodes against the KV cache and feeds the waypoint pass only what
        the cache lacks. Commentary tokens enter the waypoint pass as generated: a sample that stopped
        early carries its repeated stop id, which keeps the batch rectangular without a padding mask.
        prefix: as in `forward`. stop_ids: None for the checkpoint's, () to disable stopping.
        """
        prefix = self.prefix_embeds(image, target_points) if prefix is None else prefix
        prompt = self.prompt_ids(speed, commentary=True)
        stop_ids = self.cfg.language.stop_ids if stop_ids is None else tuple(stop_ids)
        generation = greedy_generate(self.llm, prefix, prompt, max_new_tokens, stop_ids,
                                     use_cache=use_cache, return_logits=return_logits)
        text = torch.cat([prompt, generation.tokens, _batched(WAYPOINTS_IDS, prompt.shape[0], prompt.device)], dim=1)
        past = generation.past_key_values
        queries = self.query_embeds(prompt.shape[0])
        if past is None:
            x = torch.cat([prefix, self.llm.embed_tokens(text), queries], dim=1)  # (B, S, hidden)
        else:
            # The cache covers prefix + prompt + tokens[:, :-1]: the last token, " Waypoints:" and the
            # queries are new.
            cached_text = past[0][0].shape[2] - prefix.shape[1]
            x = torch.cat([self.llm.embed_tokens(text[:, cached_text:]), queries], dim=1)  # (B, new, hidden)
        hidden, _ = self.llm.hidden_states(x, past_key_values=past)  # positions continue after the cache
        return generation, self.waypoints(hidden[:, -self.num_queries:])

    def example_inputs(self, batch: int = 1, seed: int = 0) -> dict[str, torch.Tensor]:
        """Valid random inputs: an image of the configured size, speed in [0, 15] m/s, target points
        0..30 m ahead and up to 10 m to either side."""
        gen = torch.Generator().manual_seed(seed)
        h, w = self.cfg.preprocess.resize_hw
        return {
            "image": torch.randint(0, 256, (batch, h, w, 3), dtype=torch.uint8, generator=gen),
            "speed": torch.rand(batch, 1, generator=gen) * 15,
            "target_points": torch.rand(batch, 2, 2, generator=gen) * torch.tensor([30.0, 20.0])
            - torch.tensor([0.0, 10.0]),
        }


def _check_config(cfg: TeacherConfig, scale: int) -> None:
    vis = cfg.vision
    expected_hw = (vis.image_size, cfg.num_tiles * vis.image_size)
    if tuple(cfg.preprocess.resize_hw) != expected_hw:
        raise ConfigError(
            f"teacher: preprocess.resize_hw must be {cfg.num_tiles} tiles of {vis.image_size}x{vis.image_size} "
            f"side by side, {expected_hw}, found {tuple(cfg.preprocess.resize_hw)}"
        )
    grid, rem = divmod(vis.image_size, vis.patch_size)
    if rem or abs(scale * cfg.downsample_ratio - 1) > 1e-9 or grid % scale:
        raise ConfigError(
            f"teacher: image_size {vis.image_size} must be a multiple of patch_size {vis.patch_size}, and its "
            f"{grid}x{grid} grid divisible by 1/downsample_ratio (downsample_ratio {cfg.downsample_ratio})"
        )
    ids = (*SPEED_PREFIX_IDS, *DIGIT_IDS, DOT_ID, *SPEED_SUFFIX_IDS, *DRIVING_PROMPT_IDS, *WAYPOINTS_IDS,
           *cfg.language.prompt_ids, *cfg.language.stop_ids)
    if max(ids) >= cfg.llm.vocab_size:
        raise ConfigError(
            f"teacher: prompt id {max(ids)} needs a Qwen2 vocabulary, found vocab_size {cfg.llm.vocab_size}"
        )

