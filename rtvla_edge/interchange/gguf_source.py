"""GGUF files (llama.cpp): the decoder config their metadata implies, their tensors dequantized to
fp32, and their tokenizer. Read with the `gguf` package (no llama.cpp, no pickle).

Only the `llama` architecture is read (SmolLM2, TinyLlama, Llama 2/3 without rope scaling). What
the metadata says and our decoder cannot compute is refused, never approximated: rope scaling,
partial rotary dims, a head size other than hidden/heads, mixture-of-experts.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from rtvla_edge.core.config import DecoderConfig, TransformerConfig
from rtvla_edge.core.errors import SourceFormatError, UnsupportedTensorTypeError
from rtvla_edge.core.schema import Int, Object, String, check
from rtvla_edge.interchange.bounds import (FFN, HEADS, HIDDEN, LAYERS, MAX_VOCAB, NORM_EPS, ROPE_THETA,
                                          check_head_split)
from rtvla_edge.interchange.gguf_header import check_gguf_header
from rtvla_edge.interchange.gguf_tokenizer import tokenizer_from_gguf
from rtvla_edge.interchange.source import require

ARCHITECTURES = ("llama",)
# Per-token arrays (49k+ entries each): read by the tokenizer builder, not decoded here.
_VOCAB_ARRAYS = {"tokenizer.ggml.tokens", "tokenizer.ggml.merges", "tokenizer.ggml.token_type", "tokenizer.ggml.scores"}
# llama.cpp's special-token ids (tokenizer.ggml.<name>_token_id).
SPECIAL_TOKENS = ("bos", "eos", "unknown", "unk", "padding", "separator", "sep", "cls", "mask", "eot", "eom")


@dataclass
class GgufModel:
    path: Path
    architecture: str
    name: str
    decoder: DecoderConfig
    tensors: dict  # GGUF name -> fp32 torch tensor, numpy (row-major) order
    tensor_types: dict[str, int]  # GGML type name -> how many tensors were stored in it
    tokenizer_json: str | None
    special_ids: dict[str, int]  # bos / eos / unk / padding ids the metadata names


def read_gguf(path: Path) -> GgufModel:
    gguf = require("gguf", "gguf")
    check_gguf_header(path)
    try:
        reader = gguf.GGUFReader(path)
    except (ValueError, KeyError, IndexError) as exc:  # bad magic, an unknown type id, a short file
        raise SourceFormatError(f"GGUF {path}: could not read it with the gguf package ({exc})") from None
    fields = {key: field.contents() for key, field in reader.fields.items() if key not in _VOCAB_ARRAYS}
    arch = fields.get("general.architecture")
    if arch not in ARCHITECTURES:
        raise SourceFormatError(f"GGUF {path}: general.architecture is {arch!r}; import reads {ARCHITECTURES}")
    tensors = {t.name: t for t in reader.tensors}
    check(fields, _metadata_schema(arch), label=f"GGUF {path} metadata", error=SourceFormatError)
    decoder = _decoder_config(path, fields, arch, tensors)
    return GgufModel(
        path=path, architecture=arch, name=str(fields.get("general.name", path.stem)), decoder=decoder,
        tensors={name: _dequantize(path, t) for name, t in tensors.items()},
        tensor_types=dict(Counter(t.tensor_type.name for t in reader.tensors)),
        tokenizer_json=tokenizer_from_gguf(path, reader),
        special_ids={name: fields[f"tokenizer.ggml.{name}_token_id"] for name in SPECIAL_TOKENS
                     if f"tokenizer.ggml.{name}_token_id" in fields},
    )


def _metadata_schema(arch: str) -> Object:
    """The metadata keys the decoder config is read from, in types and ranges (interchange/bounds.py)."""
    return Object(
        {f"{arch}.{key}": node for key, node in (("embedding_length", HIDDEN), ("attention.head_count", HEADS),
                                                  ("block_count", LAYERS), ("feed_forward_length", FFN),
                                                  ("attention.layer_norm_rms_epsilon", NORM_EPS))},
        {**{f"{arch}.{key}": node for key, node in (
            ("attention.head_count_kv", HEADS), ("rope.freq_base", ROPE_THETA), ("rope.scaling.type", String()),
            ("rope.dimension_count", Int(1)), ("attention.key_length", Int(1)), ("attention.value_length", Int(1)),
            ("expert_count", Int(0)))},
         **{f"tokenizer.ggml.{name}_token_id": Int(0, MAX_VOCAB) for name in SPECIAL_TOKENS},
         "general.name": String(allow_empty=True)},
        extra=True)


def _decoder_config(path: Path, fields: dict, arch: str, tensors: dict) -> DecoderConfig:
    def need(key: str):
        return fields[f"{arch}.{key}"]  # present and in range: _metadata_schema

    hidden, heads = need("embedding_length"), need("attention.head_count")
    kv_heads = fields.get(f"{arch}.attention.head_count_kv", heads)
    check_head_split(f"GGUF {path}", (f"{arch}.embedding_length", f"{arch}.attention.head_count",
                                      f"{arch}.attention.head_count_kv"), hidden, heads, kv_heads)
    head_dim = hidden // heads
    scaling = fields.get(f"{arch}.rope.scaling.type", "none")
    if scaling not in ("none", None):
        raise SourceFormatError(f"GGUF {path}: {arch}.rope.scaling.type is {scaling!r}; our RoPE computes plain "
                                f"(unscaled) rotary angles, so rope scaling is refused")
    for key in ("rope.dimension_count", "attention.key_length", "attention.value_length"):
        value = fields.get(f"{arch}.{key}")
        if value is not None and value != head_dim:
            raise SourceFormatError(f"GGUF {path}: {arch}.{key} is {value}, expected hidden/heads = {head_dim} "
                                    f"(partial rotary or a custom head size is not supported)")
    if fields.get(f"{arch}.expert_count", 0):
        raise SourceFormatError(f"GGUF {path}: a mixture-of-experts model ({arch}.expert_count = "
                                f"{fields[f'{arch}.expert_count']}) is not a decoder import reads")
    embed = tensors.get("token_embd.weight")
    if embed is None:
        raise SourceFormatError(f"GGUF {path}: no tensor 'token_embd.weight' (the token embedding)")
    transformer = TransformerConfig(
        hidden=hidden,
        layers=need("block_count"),
        heads=heads,
        kv_heads=kv_heads,
        ffn=need("feed_forward_length"),
        rope_theta=float(fields.get(f"{arch}.rope.freq_base", 10000.0)),  # llama.cpp's default when absent
        norm_eps=_shortest(need("attention.layer_norm_rms_epsilon")),
        qkv_bias=False,  # llama has none; a stray attn_q.bias would be an unmatched tensor
    )
    return DecoderConfig(transformer=transformer, vocab_size=int(embed.shape[1]),  # ggml order: (hidden, vocab)
                         tie_embeddings="output.weight" not in tensors)


def _shortest(value) -> float:
    """GGUF stores float32: 1e-5 comes back as 9.99999974e-06; the shortest decimal that is the same
    float32 is what config.json and profiles write (and the same number once added to fp32 data)."""
    import numpy as np

    return float(str(np.float32(value)))


def _dequantize(path: Path, tensor):
    import numpy as np
    import torch
    from gguf import dequantize

    try:
        values = dequantize(tensor.data, tensor.tensor_type)
    except NotImplementedError:
        raise UnsupportedTensorTypeError(
            f"GGUF {path}: tensor {tensor.name!r} is stored as {tensor.tensor_type.name}, which the gguf "
            f"package cannot dequantize (it reads F32, F16, BF16, the Q*_0/Q*_1/K quants and IQ*)"
        ) from None
    shape = tuple(int(n) for n in reversed(tensor.shape.tolist()))  # ggml lists the innermost dim first
    # A copy: F32 tensors come back as views of the memory-mapped file, which torch cannot own.
    return torch.from_numpy(np.array(values, dtype=np.float32).reshape(shape))
