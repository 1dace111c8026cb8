"""A Hugging Face `config.json` (Qwen2ForCausalLM, LlamaForCausalLM, InternVLChatModel) read into our
configs, with the field names it used, so a mismatch can be named in the source's own words.

What our decoder cannot compute is refused here, by name: rope scaling, an activation other than
SiLU, a head size other than hidden/heads, MLP biases, Qwen2's sliding window.
"""

from __future__ import annotations

import json
from pathlib import Path

from rtvla_edge.core.config import DecoderConfig, InternVitConfig, TransformerConfig
from rtvla_edge.core.errors import SourceFormatError
from rtvla_edge.interchange.targets import SourceField, decoder_fields

DECODER_ARCHITECTURES = {"Qwen2ForCausalLM": "hf-qwen2", "LlamaForCausalLM": "hf-llama"}
INTERNVL_ARCHITECTURE = "InternVLChatModel"
_LABELS = {"hidden": "hidden_size", "layers": "num_hidden_layers", "heads": "num_attention_heads",
           "kv_heads": "num_key_value_heads", "ffn": "intermediate_size", "rope_theta": "rope_theta",
           "norm_eps": "rms_norm_eps", "vocab_size": "vocab_size", "tie_embeddings": "tie_word_embeddings"}


def read_config_json(folder: Path) -> dict:
    path = folder / "config.json"
    try:
        config = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SourceFormatError(f"{path}: expected a Hugging Face config.json ({exc})") from None
    if not isinstance(config, dict):
        raise SourceFormatError(f"{path}: expected a JSON object, found {type(config).__name__}")
    return config


def architecture(config: dict, where: str) -> str:
    archs = config.get("architectures") or []
    known = [*DECODER_ARCHITECTURES, INTERNVL_ARCHITECTURE]
    if len(archs) != 1 or archs[0] not in known:
        raise SourceFormatError(f"{where}: architectures is {archs!r}; import reads one of {known}")
    return archs[0]


def decoder_from_config(config: dict, arch: str, where: str) -> tuple[DecoderConfig, list[SourceField]]:
    """Our DecoderConfig for a Qwen2/Llama config dict, and its fields under config.json's names."""
    def need(key: str):
        if key not in config:
            raise SourceFormatError(f"{where}: {arch} config lacks {key!r}")
        return config[key]

    hidden, heads = int(need("hidden_size")), int(need("num_attention_heads"))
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
    qkv_bias = True if arch == "Qwen2ForCausalLM" else bool(config.get("attention_bias", False))
    decoder = DecoderConfig(
        transformer=TransformerConfig(
            hidden=hidden, layers=int(need("num_hidden_layers")), heads=heads,
            kv_heads=int(config.get("num_key_value_heads") or heads), ffn=int(need("intermediate_size")),
            rope_theta=theta, norm_eps=float(need("rms_norm_eps")), qkv_bias=qkv_bias),
        vocab_size=int(need("vocab_size")),
        # transformers' default for both classes is False (an absent key means an untied head)
        tie_embeddings=bool(config.get("tie_word_embeddings", False)),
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
    if scaling not in (None, {}) and (scaling.get("rope_type") or scaling.get("type")) != "default":
        raise SourceFormatError(f"{where}: rope_scaling is {scaling!r}; our RoPE is plain (unscaled), so rope "
                                f"scaling is refused")
    return float(config.get("rope_theta", 10000.0)), "rope_theta"


def internvit_from_config(vision: dict, where: str) -> tuple[InternVitConfig, dict[str, tuple[str, object]]]:
    """InternVL's vision_config -> our InternVitConfig, with config.json's name and value per field."""
    names = {"width": "hidden_size", "depth": "num_hidden_layers", "heads": "num_attention_heads",
             "ffn": "intermediate_size", "patch_size": "patch_size", "image_size": "image_size",
             "norm_eps": "layer_norm_eps"}
    missing = [name for name in names.values() if name not in vision]
    if missing:
        raise SourceFormatError(f"{where}: vision_config lacks {missing}")
    if vision.get("qk_normalization") or vision.get("norm_type", "layer_norm") != "layer_norm":
        raise SourceFormatError(f"{where}: vision_config asks for qk_normalization/{vision.get('norm_type')!r}; "
                                f"our InternViT is InternViT-300M's (LayerNorm, no qk norm)")
    values = {ours: (f"vision_config.{theirs}", vision[theirs]) for ours, theirs in names.items()}
    config = InternVitConfig(**{ours: (float(v) if ours == "norm_eps" else int(v)) for ours, (_, v) in values.items()})
    return config, values
