"""A Hugging Face `config.json` (Qwen2ForCausalLM, LlamaForCausalLM, InternVLChatModel) read into our
configs, with the field names it used, so a mismatch can be named in the source's own words.

What our decoder cannot compute is refused here, by name: rope scaling, an activation other than
SiLU, a head size other than hidden/heads, MLP biases, Qwen2's sliding window.
"""

from __future__ import annotations

from pathlib import Path

from rtvla_edge.core.config import DecoderConfig, InternVitConfig, TransformerConfig
from rtvla_edge.core.errors import SourceFormatError
from rtvla_edge.core.schema import Bool, Int, Number, Object, String, check, nullable
from rtvla_edge.core.untrusted import read_json
from rtvla_edge.interchange.bounds import (FFN, HEADS, HIDDEN, LAYERS, MAX_HIDDEN, NORM_EPS, ROPE_THETA, VOCAB,
                                          check_head_split)
from rtvla_edge.interchange.targets import SourceField, decoder_fields

DECODER_ARCHITECTURES = {"Qwen2ForCausalLM": "hf-qwen2", "LlamaForCausalLM": "hf-llama"}
INTERNVL_ARCHITECTURE = "InternVLChatModel"
# A config.json is a few kB (InternVL2's, with its two sub-configs, ~10 kB).
MAX_CONFIG_BYTES = 1 << 20
ROPE = Object({}, {"rope_type": nullable(String()), "type": nullable(String()), "rope_theta": ROPE_THETA},
              extra=True)
# What a Qwen2/Llama config.json must hold, in types and ranges: a string, list or null where a number
# belongs, zero heads or 10^12 layers are refused by name (interchange/bounds.py).
DECODER_CONFIG = Object(
    {"hidden_size": HIDDEN, "num_attention_heads": HEADS, "num_hidden_layers": LAYERS, "intermediate_size": FFN,
     "rms_norm_eps": NORM_EPS, "vocab_size": VOCAB},
    {"num_key_value_heads": nullable(HEADS), "head_dim": nullable(Int(1, MAX_HIDDEN + 1)), "hidden_act": String(),
     "rope_theta": ROPE_THETA, "rope_parameters": nullable(ROPE), "rope_scaling": nullable(ROPE),
     **{flag: nullable(Bool()) for flag in ("tie_word_embeddings", "mlp_bias", "use_sliding_window",
                                            "attention_bias")}},
    extra=True)
# InternVL2's config.json: a Qwen2 config and an InternViT config inside.
INTERNVL_CONFIG = Object({"llm_config": Object({}, extra=True), "vision_config": Object({}, extra=True)},
                         {"downsample_ratio": Number(0.0, 1.0, open_low=True)}, extra=True)
VISION_CONFIG = Object(
    {"hidden_size": HIDDEN, "num_hidden_layers": LAYERS, "num_attention_heads": HEADS, "intermediate_size": FFN,
     "patch_size": Int(1, 1025), "image_size": Int(1, 16385), "layer_norm_eps": NORM_EPS},
    {"qk_normalization": nullable(Bool()), "norm_type": nullable(String())}, extra=True)
_LABELS = {"hidden": "hidden_size", "layers": "num_hidden_layers", "heads": "num_attention_heads",
           "kv_heads": "num_key_value_heads", "ffn": "intermediate_size", "rope_theta": "rope_theta",
           "norm_eps": "rms_norm_eps", "vocab_size": "vocab_size", "tie_embeddings": "tie_word_embeddings"}


def read_config_json(folder: Path) -> dict:
    path = folder / "config.json"
    config = read_json(path, MAX_CONFIG_BYTES, label=str(path), kind="a Hugging Face config.json",
                       error=SourceFormatError)
    if not isinstance(config, dict):
        raise SourceFormatError(f"{path}: expected a JSON object, found {type(config).__name__}")
    return config


def architecture(config: dict, where: str) -> str:
    archs = config.get("architectures")
    known = [*DECODER_ARCHITECTURES, INTERNVL_ARCHITECTURE]
    if not isinstance(archs, list) or len(archs) != 1 or archs[0] not in known:
        raise SourceFormatError(f"{where}: architectures is {archs!r}; import reads one of {known}")
    return archs[0]


def decoder_from_config(config: dict, arch: str, where: str) -> tuple[DecoderConfig, list[SourceField]]:
    """Our DecoderConfig for a Qwen2/Llama config dict, and its fields under config.json's names."""
    check(config, DECODER_CONFIG, label=where, error=SourceFormatError)
    hidden, heads = config["hidden_size"], config["num_attention_heads"]
    kv_heads = config.get("num_key_value_heads") or heads
    check_head_split(where, ("hidden_size", "num_attention_heads", "num_key_value_heads"), hidden, heads, kv_heads)
    if config.get("hidden_act", "silu") != "silu":
        raise SourceFormatError(f"{where}: hidden_act is {config['hidden_act']!r}; our SwiGLU computes 'silu' only")
    if config.get("head_dim") not in (None, hidden // heads):
        raise SourceFormatError(f"{where}: head_dim is {config['head_dim']}, expected hidden_size/num_attention_heads"
                                f" = {hidden // heads}")
    if config.get("mlp_bias"):
        raise SourceFormatError(f"{where}: mlp_bias is true; our SwiGLU has no biases")
    if config.get("use_sliding_window"):
        raise SourceFormatError(f"{where}: use_sliding_window is true; our attention is full causal")
    theta, theta_label = _rope_theta(config, where)
    qkv_bias = arch == "Qwen2ForCausalLM" or config.get("attention_bias") is True
    decoder = DecoderConfig(
        transformer=TransformerConfig(
            hidden=hidden, layers=config["num_hidden_layers"], heads=heads, kv_heads=kv_heads,
            ffn=config["intermediate_size"], rope_theta=theta, norm_eps=float(config["rms_norm_eps"]),
            qkv_bias=qkv_bias),
        vocab_size=config["vocab_size"],
        # transformers' default for both classes is False (an absent key means an untied head)
        tie_embeddings=config.get("tie_word_embeddings") is True,
    )
    labels = {**_LABELS, "rope_theta": theta_label,
              "qkv_bias": "(Qwen2: q/k/v biases)" if arch == "Qwen2ForCausalLM" else "attention_bias"}
    return decoder, decoder_fields(decoder, labels)


def _rope_theta(config: dict, where: str) -> tuple[float, str]:
    # transformers <5 writes rope_theta and rope_scaling; 5.x writes rope_parameters {rope_type, rope_theta}.
    params = config.get("rope_parameters")
    if isinstance(params, dict):
        if params.get("rope_type", "default") != "default":
            raise SourceFormatError(f"{where}: rope_parameters.rope_type is {params['rope_type']!r}; our RoPE is "
                                    f"plain (unscaled), so rope scaling is refused")
        return float(params.get("rope_theta", 10000.0)), "rope_parameters.rope_theta"
    scaling = config.get("rope_scaling")
    if scaling and (scaling.get("rope_type") or scaling.get("type")) != "default":
        raise SourceFormatError(f"{where}: rope_scaling is {scaling!r}; our RoPE is plain (unscaled), so rope "
                                f"scaling is refused")
    return float(config.get("rope_theta", 10000.0)), "rope_theta"


def internvit_from_config(vision: dict, where: str) -> tuple[InternVitConfig, dict[str, tuple[str, object]]]:
    """InternVL's vision_config -> our InternVitConfig, with config.json's name and value per field."""
    names = {"width": "hidden_size", "depth": "num_hidden_layers", "heads": "num_attention_heads",
             "ffn": "intermediate_size", "patch_size": "patch_size", "image_size": "image_size",
             "norm_eps": "layer_norm_eps"}
    check(vision, VISION_CONFIG, label=where, error=SourceFormatError, path="vision_config")
    if vision.get("qk_normalization") or vision.get("norm_type", "layer_norm") != "layer_norm":
        raise SourceFormatError(f"{where}: vision_config asks for qk_normalization/{vision.get('norm_type')!r}; "
                                f"our InternViT is InternViT-300M's (LayerNorm, no qk norm)")
    values = {ours: (f"vision_config.{theirs}", vision[theirs]) for ours, theirs in names.items()}
    config = InternVitConfig(**{ours: (float(v) if ours == "norm_eps" else v) for ours, (_, v) in values.items()})
    return config, values
