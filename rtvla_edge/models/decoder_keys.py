"""Pure key mappings from the published LLaMA / Qwen2 layouts onto `Decoder` (as timm's
`checkpoint_filter_fn`): no model, no files, only names and tensors in, a `KeyMapping` out.

    Hugging Face (Qwen2ForCausalLM, LlamaForCausalLM)    Decoder
      model.embed_tokens.weight                          embed_tokens.weight
      model.layers.{i}.{self_attn,mlp,*_layernorm}.*     stack.layers.{i}.(same names)
      model.norm.weight                                  stack.norm.weight
      lm_head.weight                                     lm_head.weight (untied); tied: must be absent or equal

    GGUF (llama.cpp's `llama` architecture)              Decoder
      token_embd.weight                                  embed_tokens.weight
      blk.{i}.attn_norm / ffn_norm                       stack.layers.{i}.input_layernorm / post_attention_layernorm
      blk.{i}.attn_q|attn_k|attn_v|attn_output           stack.layers.{i}.self_attn.q_proj|k_proj|v_proj|o_proj
      blk.{i}.ffn_gate|ffn_up|ffn_down                   stack.layers.{i}.mlp.gate_proj|up_proj|down_proj
      output_norm.weight / output.weight                 stack.norm.weight / lm_head.weight (absent when tied)

llama.cpp's converter permutes the rows of `attn_q` and `attn_k` so that its rope can rotate
adjacent pairs; our RoPE (as Hugging Face's) rotates the two halves of each head. Per head, rows:

    Hugging Face (half-split):  [r0 r1 ... r(h/2-1) | r(h/2) ... r(h-1)]
    GGUF (interleaved):         [r0 r(h/2) r1 r(h/2+1) ...]

`unpermute_rope_rows` undoes it (`attn_k` with the KV head count).
"""

from __future__ import annotations

import re

import torch

from rtvla_edge.core.config import DecoderConfig
from rtvla_edge.models.keymap import KeyMapping

_HF_LAYER = re.compile(r"model\.layers\.(\d+)\.(.+)")
_GGUF_LAYER = re.compile(r"blk\.(\d+)\.(\w+)\.(weight|bias)")
_GGUF_NAMES = {
    "attn_norm": "input_layernorm", "ffn_norm": "post_attention_layernorm",
    "attn_q": "self_attn.q_proj", "attn_k": "self_attn.k_proj", "attn_v": "self_attn.v_proj",
    "attn_output": "self_attn.o_proj",
    "ffn_gate": "mlp.gate_proj", "ffn_up": "mlp.up_proj", "ffn_down": "mlp.down_proj",
}


def hf_decoder_state_dict(state_dict: dict[str, torch.Tensor], cfg: DecoderConfig) -> KeyMapping:
    """Map a Hugging Face `Qwen2ForCausalLM` / `LlamaForCausalLM` state dict onto `Decoder`."""
    out = KeyMapping()
    for key, tensor in state_dict.items():
        layer = _HF_LAYER.fullmatch(key)
        if key == "model.embed_tokens.weight":
            out.put("embed_tokens.weight", tensor, key)
        elif key == "model.norm.weight":
            out.put("stack.norm.weight", tensor, key)
        elif key == "lm_head.weight":
            if not cfg.tie_embeddings:
                out.put("lm_head.weight", tensor, key)
            elif torch.equal(tensor, state_dict.get("model.embed_tokens.weight", tensor[:0])):
                out.drop(key, "tied: the same matrix as model.embed_tokens.weight")
            else:
                out.unmatched.append(key)  # a tied config with its own head: not ours to discard
        elif layer and layer.group(2).endswith("rotary_emb.inv_freq"):
            out.drop(key, "RoPE frequencies, recomputed from rope_theta")
        elif layer:
            out.put(f"stack.layers.{layer.group(1)}.{layer.group(2)}", tensor, key)
        else:
            out.unmatched.append(key)
    return out


def gguf_llama_state_dict(tensors: dict[str, torch.Tensor], cfg: DecoderConfig) -> KeyMapping:
    """Map dequantized GGUF `llama` tensors (numpy order: (out, in)) onto `Decoder`."""
    t = cfg.transformer
    out = KeyMapping()
    for key, tensor in tensors.items():
        layer = _GGUF_LAYER.fullmatch(key)
        if key == "token_embd.weight":
            out.put("embed_tokens.weight", tensor, key)
        elif key == "output_norm.weight":
            out.put("stack.norm.weight", tensor, key)
        elif key == "output.weight" and not cfg.tie_embeddings:
            out.put("lm_head.weight", tensor, key)
        elif key == "rope_freqs.weight":
            out.unmatched.append(key)  # llama-3 style rope scaling factors: refused by the config reader
        elif layer and layer.group(2) in _GGUF_NAMES:
            index, name, kind = layer.groups()
            if name == "attn_q":
                tensor = unpermute_rope_rows(tensor, t.heads)
            elif name == "attn_k":
                tensor = unpermute_rope_rows(tensor, t.kv_heads)
            out.put(f"stack.layers.{index}.{_GGUF_NAMES[name]}.{kind}", tensor, key)
        else:
            out.unmatched.append(key)
    return out


def unpermute_rope_rows(weight: torch.Tensor, heads: int) -> torch.Tensor:
    """Inverse of llama.cpp's `permute` (convert_hf_to_gguf.py) on a (heads * head_dim, ...) weight."""
    rows = weight.shape[0]
    return (weight.reshape(heads, rows // heads // 2, 2, *weight.shape[1:])  # (h, hd/2, 2, ...)
            .transpose(1, 2)  # (h, 2, hd/2, ...): halves back together
            .reshape(weight.shape))
