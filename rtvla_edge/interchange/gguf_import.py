"""A GGUF file as an import `Source`: a decoder (the student's, or the teacher's LLM)."""

from __future__ import annotations

from pathlib import Path

from rtvla_edge.core.config import ModelConfig, StudentConfig
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.interchange.gguf_source import read_gguf
from rtvla_edge.interchange.source import Source
from rtvla_edge.interchange.targets import decoder_fields, target_decoder
from rtvla_edge.models.decoder_keys import gguf_llama_state_dict

_LABELS = {  # our decoder field -> the GGUF metadata key that states it
    "hidden": "llama.embedding_length", "layers": "llama.block_count", "heads": "llama.attention.head_count",
    "kv_heads": "llama.attention.head_count_kv", "ffn": "llama.feed_forward_length",
    "rope_theta": "llama.rope.freq_base", "norm_eps": "llama.attention.layer_norm_rms_epsilon",
    "qkv_bias": "(llama: no q/k/v biases)", "vocab_size": "token_embd.weight rows",
    "tie_embeddings": "(no output.weight: tied)",
}


def gguf_source(path: Path) -> Source:
    model = read_gguf(path)

    def mapping(target: ModelConfig, part: str):
        prefix = "decoder." if isinstance(target, StudentConfig) else "llm."
        return {part: gguf_llama_state_dict(model.tensors, target_decoder(target)).prefixed(prefix)}

    labels = dict(_LABELS)
    if not model.decoder.tie_embeddings:
        labels["tie_embeddings"] = "(has output.weight: untied)"
    types = ", ".join(f"{n} {t}" for t, n in sorted(model.tensor_types.items()))
    return Source(
        format="gguf", path=path, kind="student", part="decoder", parts=("decoder",),
        description=f"GGUF {model.architecture} '{model.name}', {len(model.tensors)} tensors ({types})",
        tensor_count=len(model.tensors), tensor_files={name: path.name for name in model.tensors},
        map=mapping, files={path.name: sha256_file(path)}, decoder=model.decoder,
        decoder_fields=decoder_fields(model.decoder, labels), tokenizer_json=model.tokenizer_json,
        stored_as=model.tensor_types,
        notes=[f"dequantized to fp32 ({types})", f"special ids from metadata: {model.special_ids}"],
    )
