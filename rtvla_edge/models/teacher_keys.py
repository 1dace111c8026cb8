"""Pure key mappings onto `SimLingoTeacher` from InternVL2-1B's Hugging Face layout and from SimLingo's
released state dict (as timm's `checkpoint_filter_fn`: names and tensors in, `KeyMapping`s out).

    InternVL2-1B                            SimLingoTeacher        part
      vision_model.*                        vision_model.*         vision (names kept: the modules mirror InternViT's)
      mlp1.{0,1,3}.*                        mlp1.*                 projector
      language_model.{model.*,lm_head.*}    llm.* (decoder_keys)   decoder

    SimLingo (pytorch_model.pt)
      vision_model.image_encoder.model.vision_model.*                    vision_model.*
      vision_model.image_encoder.model.mlp1.*                            mlp1.*
      language_model.model.base_model.model.model.{embed_tokens,norm}.*  llm.{embed_tokens,stack.norm}.*
      language_model.model.base_model.model.model.layers.{i}.<linear>.{base_layer.weight, base_layer.bias,
          lora_A.default.weight, lora_B.default.weight}                 llm.stack.layers.{i}.<linear>.* merged:
                                                                         W + (alpha / r) * B @ A
      language_model.model.base_model.model.lm_head.weight               llm.lm_head.weight
      adaptors.driving.{query_embeds_wps, query_embeds_speed,
                        route_head.*, speed_wps_head.*}                  the same names, at the top
      wp_encoder.mlp.*                                                   wp_encoder.mlp.*
      adaptors.language.{embed_tokens,lm_head}.weight                    dropped: SimLingo's LanguageAdaptor holds
                                                                         the LLM's own modules (checked equal)
      ...base_model.model.embed_tokens.weight                            dropped likewise (SimLingo sets
                                                                         `model.embed_tokens` on the LLM wrapper)
"""

from __future__ import annotations

import re

import torch

from rtvla_edge.core.config import TeacherConfig
from rtvla_edge.core.errors import LoraMismatchError
from rtvla_edge.models.decoder_keys import hf_decoder_state_dict
from rtvla_edge.models.keymap import KeyMapping

ADAPTOR_KEYS = ("query_embeds_wps", "query_embeds_speed", "route_head.", "speed_wps_head.", "wp_encoder.")
_SIMLINGO_VISION = "vision_model.image_encoder.model."
_SIMLINGO_LLM = "language_model.model.base_model.model."
_LORA = re.compile(r"(.+)\.(base_layer\.weight|base_layer\.bias|lora_A\.default\.weight|lora_B\.default\.weight)")


def internvl_teacher_state_dict(state_dict: dict[str, torch.Tensor], cfg: TeacherConfig) -> dict[str, KeyMapping]:
    """InternVL2-1B's weights -> the teacher's vision, projector and decoder (the adaptors are not in it)."""
    vision, projector, language, other = KeyMapping(), KeyMapping(), {}, KeyMapping()
    for key, tensor in state_dict.items():
        if key.startswith("vision_model."):
            vision.put(key, tensor, key)
        elif key.startswith("mlp1."):
            projector.put(key, tensor, key)
        elif key.startswith("language_model."):
            language[key.removeprefix("language_model.")] = tensor
        else:
            other.unmatched.append(key)
    decoder = _renamed(hf_decoder_state_dict(language, cfg.llm).prefixed("llm."), "language_model.")
    decoder.unmatched += other.unmatched
    return {"vision": vision, "projector": projector, "decoder": decoder}


def simlingo_teacher_state_dict(state_dict: dict[str, torch.Tensor], cfg: TeacherConfig,
                                lora_scale: float) -> dict[str, KeyMapping]:
    """SimLingo's released state dict -> every part of the teacher, LoRA pairs merged with
    `lora_scale` = alpha / r (from its Hydra config)."""
    vision, projector, adaptors, leftover = KeyMapping(), KeyMapping(), KeyMapping(), KeyMapping()
    language: dict[str, torch.Tensor] = {}
    for key, tensor in state_dict.items():
        if key.startswith(_SIMLINGO_VISION + "vision_model."):
            vision.put(key.removeprefix(_SIMLINGO_VISION), tensor, key)
        elif key.startswith(_SIMLINGO_VISION + "mlp1."):
            projector.put(key.removeprefix(_SIMLINGO_VISION), tensor, key)
        elif key.startswith(_SIMLINGO_LLM):
            language[key.removeprefix(_SIMLINGO_LLM)] = tensor
        elif key.startswith("adaptors.driving.") and key.removeprefix("adaptors.driving.").startswith(ADAPTOR_KEYS):
            adaptors.put(key.removeprefix("adaptors.driving."), tensor, key)
        elif key.startswith("wp_encoder.mlp."):
            adaptors.put(key, tensor, key)
        elif key in ("adaptors.language.embed_tokens.weight", "adaptors.language.lm_head.weight"):
            twin = _SIMLINGO_LLM + ("model.embed_tokens.weight" if "embed" in key else "lm_head.weight")
            _drop_twin(leftover, state_dict, key, twin, "SimLingo's LanguageAdaptor shares the LLM's module")
        else:
            leftover.unmatched.append(key)
    if "embed_tokens.weight" in language:  # SimLingo's `self.model.embed_tokens = base_model.embed_tokens`
        twin = _SIMLINGO_LLM + "model.embed_tokens.weight"
        _drop_twin(leftover, state_dict, _SIMLINGO_LLM + "embed_tokens.weight", twin,
                   "SimLingo registers the LLM's embedding a second time on its wrapper")
        del language["embed_tokens.weight"]
    merged, lora_sources = merge_lora(language, lora_scale, _SIMLINGO_LLM)
    decoder = _renamed(hf_decoder_state_dict(merged, cfg.llm).prefixed("llm."), _SIMLINGO_LLM)
    for key, sources in decoder.sources.items():  # a merged weight came from its base and both LoRA factors
        decoder.sources[key] = tuple(s for src in sources for s in lora_sources.get(src, (src,)))
    decoder.dropped.update(leftover.dropped)
    decoder.unmatched += leftover.unmatched
    return {"vision": vision, "projector": projector, "decoder": decoder, "adaptors": adaptors}


def merge_lora(state_dict: dict[str, torch.Tensor], scale: float, prefix: str = ""):
    """PEFT LoRA modules -> plain weights: W + scale * B @ A (biases as they are).

    Returns (merged state dict, merged key -> the full source keys it came from)."""
    groups: dict[str, dict[str, torch.Tensor]] = {}
    merged = {}
    for key, tensor in state_dict.items():
        match = _LORA.fullmatch(key)
        if match:
            groups.setdefault(match.group(1), {})[match.group(2)] = tensor
        else:
            merged[key] = tensor
    sources = {}
    for module, parts in groups.items():
        base, a, b = (parts.get(n) for n in ("base_layer.weight", "lora_A.default.weight", "lora_B.default.weight"))
        where = prefix + module
        if base is None or (a is None) != (b is None):
            raise LoraMismatchError(f"LoRA module {where}: expected base_layer.weight with a lora_A/lora_B pair, "
                                    f"found {sorted(parts)}")
        weight = base.float()
        if a is not None:
            if a.ndim != 2 or b.ndim != 2 or a.shape[0] != b.shape[1] or b.shape[0] != base.shape[0] \
                    or a.shape[1] != base.shape[1]:
                raise LoraMismatchError(
                    f"LoRA module {where}: lora_B {tuple(b.shape)} @ lora_A {tuple(a.shape)} does not fit "
                    f"base_layer.weight {tuple(base.shape)} (expected B (out, r), A (r, in) with one rank r)")
            weight = weight + scale * (b.float() @ a.float())
        merged[module + ".weight"] = weight
        sources[prefix + module + ".weight"] = tuple(prefix + module + "." + n for n in sorted(parts) if n != "base_layer.bias")
        if "base_layer.bias" in parts:
            merged[module + ".bias"] = parts["base_layer.bias"]
            sources[prefix + module + ".bias"] = (prefix + module + ".base_layer.bias",)
    return merged, sources


def _renamed(mapping: KeyMapping, source_prefix: str) -> KeyMapping:
    """Source keys as the file names them (the decoder mapping saw them with `source_prefix` cut)."""
    return KeyMapping(mapping.tensors, {k: tuple(source_prefix + s for s in v) for k, v in mapping.sources.items()},
                      {source_prefix + k: r for k, r in mapping.dropped.items()},
                      [source_prefix + k for k in mapping.unmatched])


def _drop_twin(mapping: KeyMapping, state_dict, key: str, twin: str, reason: str) -> None:
    if twin in state_dict and torch.equal(state_dict[key], state_dict[twin]):
        mapping.drop(key, f"{reason} (equal to {twin})")
    else:
        mapping.unmatched.append(key)  # a different tensor under an alias name is not ours to discard
