"""Architecture as data: frozen dataclasses for the student and the teacher.

A config is serialised into every checkpoint (`to_dict`) and read back strictly (`from_dict`): an
unknown, missing or ill-typed field is a `ConfigError` that names it, never a silent default.
Deployment data (opset, providers, tolerances) lives in profiles, not here.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Union

from rtvla_edge.core.errors import ConfigError


@dataclass(frozen=True)
class PreprocessConfig:
    """Raw camera frame -> graph input. Crop and resize happen outside the graph (see bundle)."""

    crop_bottom_fraction: float = 4.8 / 16  # SimLingo cuts the bonnet: 1024x512 -> 1024x359
    resize_hw: tuple[int, int] = (224, 448)  # (height, width) the vision encoder sees
    interpolation: str = "bicubic"
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)  # ImageNet, RGB order
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class CameraConfig:
    """The front camera the model was trained with (SimLingo's), for projection and the CARLA agent."""

    width: int = 1024
    height: int = 512
    fov_deg: float = 110.0
    x: float = -1.5  # metres, ego frame: x forward, y right, z up
    y: float = 0.0
    z: float = 2.0


@dataclass(frozen=True)
class EvaConfig:
    """EVA-02 as timm's `Eva` with `eva02_*` settings (patch 14, 2D RoPE, SwiGLU)."""

    width: int = 384
    depth: int = 12
    heads: int = 6
    patch_size: int = 14
    mlp_ratio: float = 4 * 2 / 3
    qkv_fused: bool = True  # Tiny/Small: one qkv matrix + q/v biases; Base/Large: q/k/v_proj
    sub_ln: bool = False  # Base/Large: LayerNorm inside the SwiGLU MLP (timm `scale_mlp`)
    ref_feat_shape: tuple[int, int] = (16, 16)  # RoPE grid the pre-training used (224 / 14)
    norm_eps: float = 1e-6


@dataclass(frozen=True)
class TransformerConfig:
    """A LLaMA / Qwen2 block stack: RMSNorm, RoPE from position ids, grouped-query attention, SwiGLU."""

    hidden: int
    layers: int
    heads: int
    kv_heads: int
    ffn: int
    rope_theta: float = 10000.0
    norm_eps: float = 1e-6
    qkv_bias: bool = False  # Qwen2 has q/k/v biases, LLaMA does not

    @property
    def head_dim(self) -> int:
        return self.hidden // self.heads


@dataclass(frozen=True)
class DecoderConfig:
    transformer: TransformerConfig
    vocab_size: int = 151655
    tie_embeddings: bool = True


@dataclass(frozen=True)
class DrivingConfig:
    transformer: TransformerConfig
    num_queries: int = 8  # m learned query tokens q^m
    num_path: int = 20  # path waypoints, 1 m apart
    num_speed: int = 10  # speed waypoints, 0.25 s apart
    state_mlp_hidden: int = 256  # width inside the speed and target-point MLPs
    head_hidden: int = 256


@dataclass(frozen=True)
class ResamplerConfig:
    """Flamingo's Perceiver Resampler, at the vision width, projected to the decoder width."""

    num_latents: int = 32
    depth: int = 2
    heads: int = 8
    dim_head: int = 64
    ffn_mult: int = 4


@dataclass(frozen=True)
class LanguageConfig:
    """The commentary contract the language branch was trained with (Qwen2 token ids)."""

    # "<|im_start|>user\nWhat should the ego do next?<|im_end|>\n<|im_start|>assistant\n"
    prompt_ids: tuple[int, ...] = (
        151644, 872, 198, 3838, 1265, 279, 36274, 653, 1790, 30, 151645, 198, 151644, 77091, 198,
    )
    stop_ids: tuple[int, ...] = (151645, 151643)  # <|im_end|>, <|endoftext|>
    max_new_tokens: int = 100


@dataclass(frozen=True)
class StudentConfig:
    vision: EvaConfig
    driving: DrivingConfig
    resampler: ResamplerConfig
    decoder: DecoderConfig
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    language: LanguageConfig = field(default_factory=LanguageConfig)
    kind: str = "student"

    @property
    def grid_hw(self) -> tuple[int, int]:
        h, w = self.preprocess.resize_hw
        return h // self.vision.patch_size, w // self.vision.patch_size


@dataclass(frozen=True)
class InternVitConfig:
    """InternViT-300M-448px: LayerNorm, GELU MLP, qkv bias, layer scale, cls + absolute positions."""

    width: int = 1024
    depth: int = 24
    heads: int = 16
    ffn: int = 4096
    patch_size: int = 14
    image_size: int = 448
    norm_eps: float = 1e-6


@dataclass(frozen=True)
class TeacherConfig:
    """SimLingo (InternVL2-1B): two 448 tiles -> pixel shuffle 0.5 -> MLP projector -> Qwen2-0.5B."""

    vision: InternVitConfig
    llm: DecoderConfig
    num_tiles: int = 2
    downsample_ratio: float = 0.5
    num_path: int = 20
    num_speed: int = 10
    preprocess: PreprocessConfig = field(
        default_factory=lambda: PreprocessConfig(resize_hw=(448, 896))
    )
    camera: CameraConfig = field(default_factory=CameraConfig)
    language: LanguageConfig = field(default_factory=LanguageConfig)
    kind: str = "teacher"


ModelConfig = Union[StudentConfig, TeacherConfig]
_KINDS = {"student": StudentConfig, "teacher": TeacherConfig}


def to_dict(config: Any) -> dict:
    """A plain dict of lists and scalars (JSON- and TOML-friendly, weights_only-safe)."""

    def plain(value):
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(dataclasses.asdict(config))


def from_dict(data: dict) -> ModelConfig:
    """Strictly rebuild a student or teacher config; the `kind` field picks which."""
    if not isinstance(data, dict):
        raise ConfigError(f"model config: expected a table/dict, found {type(data).__name__}")
    kind = data.get("kind", "student")
    if kind not in _KINDS:
        raise ConfigError(f"model config: kind must be one of {sorted(_KINDS)}, found {kind!r}")
    return _build(_KINDS[kind], data, "model")


def _build(cls: type, data: Any, where: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table for {cls.__name__}, found {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {unknown} for {cls.__name__}; known: {sorted(fields)}")
    values = {}
    for name, f in fields.items():
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where}: missing field {name!r} of {cls.__name__}")
            continue
        values[name] = _coerce(hints[name], data[name], f"{where}.{name}")
    config = cls(**values)
    _check(config, where)
    return config


def _coerce(hint: Any, value: Any, where: str):
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where)
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, found {type(value).__name__}")
        item_types = typing.get_args(hint)
        if len(item_types) == 2 and item_types[1] is Ellipsis:
            item_types = (item_types[0],) * len(value)
        elif len(item_types) != len(value):
            raise ConfigError(f"{where}: expected {len(item_types)} values, found {len(value)}")
        return tuple(_coerce(t, v, f"{where}[{i}]") for i, (t, v) in enumerate(zip(item_types, value)))
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, bool, str):
        if not isinstance(value, hint) or (hint is int and isinstance(value, bool)):
            raise ConfigError(f"{where}: expected {hint.__name__}, found {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported field type {hint!r}")


def _check(config: Any, where: str) -> None:
    """Consistency rules that a shape error deep inside a forward pass would otherwise report."""
    if isinstance(config, TransformerConfig):
        if config.hidden % config.heads or config.heads % config.kv_heads:
            raise ConfigError(
                f"{where}: hidden ({config.hidden}) must divide by heads ({config.heads}) and heads by "
                f"kv_heads ({config.kv_heads})"
            )
        if config.head_dim % 2:
            raise ConfigError(f"{where}: RoPE needs an even head dim, found {config.head_dim}")
    if isinstance(config, EvaConfig) and (config.width % config.heads or (config.width // config.heads) % 4):
        raise ConfigError(f"{where}: EVA-02 2D RoPE needs width/heads divisible by 4, found {config.width}/{config.heads}")
    if isinstance(config, StudentConfig):
        h, w = config.preprocess.resize_hw
        p = config.vision.patch_size
        if h % p or w % p:
            raise ConfigError(f"{where}.preprocess.resize_hw: {h}x{w} must be multiples of the patch size {p}")
