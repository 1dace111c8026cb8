"""Which architecture an import fills, and the field-by-field check of the source's own config
against it: a mismatch names both values, the source's under the source's own field name.

Rules: `--into BASE.pt` fills BASE's architecture; `--profile` fills the profile's; with neither, a
decoder source fills rtvla-small with the decoder (and its vocabulary and language ids) that the
source describes, and a teacher source fills `simlingo`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from rtvla_edge.core.config import DecoderConfig, LanguageConfig, ModelConfig, StudentConfig
from rtvla_edge.core.errors import SourceConfigMismatchError

DEFAULT_STUDENT = "rtvla-small"
DEFAULT_TEACHER = "simlingo"
# The commentary question as text: LanguageConfig.prompt_ids are its Qwen2 ids; another tokenizer
# (SmolLM2's) gets its own ids for the same text.
COMMENTARY_PROMPT = "<|im_start|>user\nWhat should the ego do next?<|im_end|>\n<|im_start|>assistant\n"
STOP_TOKENS = ("<|im_end|>", "<|endoftext|>")

# The decoder fields a source's config states; each reader names its own field for each.
DECODER_FIELDS = ("hidden", "layers", "heads", "kv_heads", "ffn", "rope_theta", "norm_eps", "qkv_bias",
                  "vocab_size", "tie_embeddings")


@dataclass(frozen=True)
class SourceField:
    """One field the source's config states, under the source's own name (`config.json hidden_size`)."""

    ours: str  # one of DECODER_FIELDS, or a dotted path into the target config
    label: str
    value: object


def decoder_fields(cfg: DecoderConfig, labels: dict[str, str]) -> list[SourceField]:
    """The source's decoder, field by field, named by `labels` (our field -> the source's name)."""
    return [SourceField(name, labels[name], _decoder_value(cfg, name)) for name in DECODER_FIELDS]


def _decoder_value(cfg: DecoderConfig, name: str):
    return getattr(cfg, name) if name in ("vocab_size", "tie_embeddings") else getattr(cfg.transformer, name)


def check_decoder(fields: list[SourceField], target: DecoderConfig, target_label: str, source_label: str) -> None:
    """Every field the source states must equal the target's; all mismatches in one error."""
    wrong = []
    for field in fields:
        ours = _decoder_value(target, field.ours)
        if not _same(field.value, ours):
            where = f"decoder.{field.ours}" if field.ours in ("vocab_size", "tie_embeddings") else \
                f"decoder.transformer.{field.ours}"
            wrong.append(f"{field.label} = {field.value!r} vs {where} = {ours!r}")
    if wrong:
        raise SourceConfigMismatchError(
            f"{source_label}: its decoder is not the one {target_label} describes ({len(wrong)} field(s), "
            f"source vs target): " + "; ".join(wrong)
            + ". Pass a --profile whose decoder matches, or leave out --profile and --into to take the source's")


def _same(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return abs(float(a) - float(b)) <= 1e-6 * max(abs(float(a)), abs(float(b)))
    return a == b


def with_decoder(config: ModelConfig, decoder: DecoderConfig, language: LanguageConfig | None) -> ModelConfig:
    """`config` with its decoder (the student's `decoder`, the teacher's `llm`) and language replaced."""
    changes = {"decoder" if isinstance(config, StudentConfig) else "llm": decoder}
    if language is not None:
        changes["language"] = language
    return dataclasses.replace(config, **changes)


def language_from_tokenizer(tokenizer_json: str, max_new_tokens: int) -> LanguageConfig | None:
    """The commentary prompt and stop ids in this tokenizer's ids (None when it lacks ChatML's tokens)."""
    from tokenizers import Tokenizer

    tokenizer = Tokenizer.from_str(tokenizer_json)
    stops = tuple(i for i in (tokenizer.token_to_id(t) for t in STOP_TOKENS) if i is not None)
    if tokenizer.token_to_id("<|im_start|>") is None or not stops:
        return None
    ids = tuple(tokenizer.encode(COMMENTARY_PROMPT, add_special_tokens=False).ids)
    return LanguageConfig(prompt_ids=ids, stop_ids=stops, max_new_tokens=max_new_tokens)


def check_language(derived: LanguageConfig, target: LanguageConfig, target_label: str, source_label: str) -> None:
    if (derived.prompt_ids, derived.stop_ids) != (target.prompt_ids, target.stop_ids):
        raise SourceConfigMismatchError(
            f"{source_label}'s tokenizer gives the commentary prompt ids {list(derived.prompt_ids)} and stop ids "
            f"{list(derived.stop_ids)}, but {target_label} language has {list(target.prompt_ids)} and "
            f"{list(target.stop_ids)}: a decoder must be prompted in its own tokenizer's ids")


def target_decoder(config: ModelConfig) -> DecoderConfig:
    return config.decoder if isinstance(config, StudentConfig) else config.llm


def default_profile(kind: str) -> str:
    return DEFAULT_TEACHER if kind == "teacher" else DEFAULT_STUDENT


def check_values(pairs: list[tuple[str, object, str, object]], source_label: str, target_label: str) -> None:
    """(source field, its value, our field, its value) pairs that must agree; all mismatches in one error."""
    wrong = [f"{theirs} = {a!r} vs {ours} = {b!r}" for theirs, a, ours, b in pairs if not _same(a, b)]
    if wrong:
        raise SourceConfigMismatchError(f"{source_label}: not the architecture {target_label} describes "
                                        f"(source vs target): " + "; ".join(wrong))
