"""A Hugging Face folder as an import `Source`: Qwen2/Llama -> a decoder; InternVL2 -> the teacher."""

from __future__ import annotations

from pathlib import Path

from rtvla_edge.core.config import ModelConfig, StudentConfig, TeacherConfig
from rtvla_edge.core.errors import SourceFormatError, WeightsImportError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.core.schema import check
from rtvla_edge.core.untrusted import decode_text, read_bounded
from rtvla_edge.interchange.hf_config import (
    DECODER_ARCHITECTURES,
    INTERNVL_ARCHITECTURE,
    INTERNVL_CONFIG,
    architecture,
    decoder_from_config,
    internvit_from_config,
    read_config_json,
)
from rtvla_edge.interchange.source import Source
from rtvla_edge.interchange.targets import check_values, target_decoder
from rtvla_edge.interchange.tensor_files import read_hf_folder
from rtvla_edge.models.decoder_keys import hf_decoder_state_dict

TOKENIZER_NAME = "tokenizer.json"
MAX_TOKENIZER_BYTES = 64 << 20  # Qwen2's tokenizer.json is 7 MB, Gemma's 34 MB


def hf_source(folder: Path) -> Source:
    config = read_config_json(folder)
    where = str(folder / "config.json")
    arch = architecture(config, where)
    if arch == INTERNVL_ARCHITECTURE:
        return _internvl_source(folder, config, where)
    decoder, fields = decoder_from_config(config, arch, where)
    weights = read_hf_folder(folder)

    def mapping(target: ModelConfig, part: str):
        prefix = "decoder." if isinstance(target, StudentConfig) else "llm."
        return {"decoder": hf_decoder_state_dict(weights.tensors, target_decoder(target)).prefixed(prefix)}

    t = decoder.transformer
    return Source(
        format=DECODER_ARCHITECTURES[arch], path=folder, kind="student", part="decoder", parts=("decoder",),
        description=(f"Hugging Face {arch} ({t.layers} layers, {t.hidden} wide, vocab {decoder.vocab_size}), "
                     f"{len(weights.tensors)} tensors in {len(weights.files)} file(s)"),
        tensor_count=len(weights.tensors), tensor_files=weights.tensor_files, map=mapping,
        files={**weights.files, "config.json": sha256_file(folder / "config.json"), **_tokenizer_hash(folder)},
        decoder=decoder, decoder_fields=fields, tokenizer_json=read_tokenizer(folder),
        stored_as=weights.stored_as,
    )


def _internvl_source(folder: Path, config: dict, where: str) -> Source:
    from rtvla_edge.models.teacher_keys import internvl_teacher_state_dict

    check(config, INTERNVL_CONFIG, label=where, error=SourceFormatError)
    llm_config = config["llm_config"]
    llm_arch = architecture(llm_config, f"{where} llm_config")
    if llm_arch != "Qwen2ForCausalLM":
        raise SourceFormatError(f"{where}: llm_config is a {llm_arch}; the SimLingo teacher's LLM is Qwen2")
    decoder, fields = decoder_from_config(llm_config, llm_arch, f"{where} llm_config")
    vision, vision_values = internvit_from_config(config["vision_config"], where)
    weights = read_hf_folder(folder)

    def mapping(target: ModelConfig, part: str):
        if not isinstance(target, TeacherConfig):
            raise WeightsImportError(f"{folder}: an InternVL2 folder fills the teacher; the target is a {target.kind}")
        pairs = [(label, value, f"vision.{ours}", getattr(target.vision, ours))
                 for ours, (label, value) in vision_values.items()]
        pairs.append(("downsample_ratio", config.get("downsample_ratio"), "downsample_ratio", target.downsample_ratio))
        check_values(pairs, where, "the target teacher")
        return internvl_teacher_state_dict(weights.tensors, target)

    return Source(
        format="internvl2", path=folder, kind="teacher", part="teacher", parts=("teacher",),
        description=(f"Hugging Face InternVLChatModel (InternViT {vision.width}x{vision.depth} + Qwen2 "
                     f"{decoder.transformer.hidden}x{decoder.transformer.layers}), {len(weights.tensors)} tensors"),
        tensor_count=len(weights.tensors), tensor_files=weights.tensor_files, map=mapping,
        files={**weights.files, "config.json": sha256_file(folder / "config.json"), **_tokenizer_hash(folder)},
        decoder=decoder, decoder_fields=fields, tokenizer_json=read_tokenizer(folder),
        stored_as=weights.stored_as, notes=["SimLingo's adaptors (wp_encoder, queries, heads) are not in InternVL2"],
    )


def read_tokenizer(folder: Path) -> str | None:
    """tokenizer.json beside the weights, checked to load with `tokenizers`; None when there is none."""
    path = folder / TOKENIZER_NAME
    if not path.is_file():
        return None
    raw = read_bounded(path, MAX_TOKENIZER_BYTES, label=str(path), error=SourceFormatError, kind="a tokenizer.json")
    text = decode_text(raw, label=str(path), error=SourceFormatError)
    try:
        from tokenizers import Tokenizer

        Tokenizer.from_str(text)
    except Exception as exc:  # tokenizers raises a bare Exception for malformed JSON
        raise SourceFormatError(f"{path}: expected a Hugging Face tokenizer.json, could not load it ({exc})") from None
    return text


def _tokenizer_hash(folder: Path) -> dict[str, str]:
    path = folder / TOKENIZER_NAME
    return {TOKENIZER_NAME: sha256_file(path)} if path.is_file() else {}
