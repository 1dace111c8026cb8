"""`rtvla-edge import`: published weights -> an rtvla-edge checkpoint, strictly accounted.

    source --detect--> Source (its tensors' mapping, its own config, hashes, tokenizer)
           --target--> the architecture to fill (--into BASE.pt, --profile, or the source's own)
           --fill----> every key of the imported part from the source; the other parts from BASE
                       or seeded; every source tensor used or listed as dropped
           --save----> checkpoint with provenance metadata (and the tokenizer) written atomically
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from rtvla_edge.core.config import ModelConfig
from rtvla_edge.core.errors import CheckpointError, SourceConfigMismatchError, SourceTensorError, WeightsImportError
from rtvla_edge.interchange.detect import open_source
from rtvla_edge.interchange.source import Source
from rtvla_edge.interchange.targets import (
    check_decoder,
    check_language,
    default_profile,
    language_from_tokenizer,
    target_decoder,
    with_decoder,
)
from rtvla_edge.models.keymap import KeyMapping

# Each model's parts, as the state-dict key prefixes that make them up.
PARTS = {
    "student": {"vision": ("vision.",), "driving": ("driving.",), "resampler": ("resampler.",),
                "decoder": ("decoder.",)},
    "teacher": {"vision": ("vision_model.",), "projector": ("mlp1.",), "decoder": ("llm.",),
                "adaptors": ("wp_encoder.", "query_embeds_wps", "query_embeds_speed", "route_head.",
                             "speed_wps_head.")},
}
_LISTED = 8


@dataclass
class ImportResult:
    path: Path
    source: Source
    config: ModelConfig
    imported: list[str]  # parts filled from the source
    seeded: list[str]  # parts that hold seeded random weights
    kept: list[str]  # parts kept from --into
    used: int  # source tensors that became weights
    dropped: dict[str, str] = field(default_factory=dict)  # source tensor -> why
    widened: dict[str, int] = field(default_factory=dict)  # source dtype -> tensors widened to fp32
    metadata: dict = field(default_factory=dict)
    model: object = field(default=None, repr=False)  # the filled model (eval mode), as saved


def import_weights(source, output, *, profile: str | None = None, into=None, part: str | None = None,
                   seed: int = 0, force: bool = False, progress=lambda message: None) -> ImportResult:
    """Turn the weights at `source` into a checkpoint at `output` (see the module docstring)."""
    source, output = Path(source), Path(output)
    if output.exists() and not force:
        raise CheckpointError(f"checkpoint {output}: expected a new file, found an existing one; pass --force")
    if not output.parent.is_dir():  # before minutes of reading, not after
        raise CheckpointError(f"checkpoint {output}: cannot write it, directory {output.parent} does not exist")
    progress(f"read {source}")
    src = open_source(source)
    progress(f"detected {src.description}")
    part = part or src.part
    if part not in src.parts:
        raise WeightsImportError(f"{source}: a {src.format} source fills --part {' or '.join(src.parts)}, "
                                 f"not {part!r}")
    config, base, base_label = _target(src, profile, into)
    kind_parts = PARTS[config.kind]
    mappings = src.map(config, part)
    model, seeded, kept = _base_model(config, base, seed, kind_parts, set(mappings))
    used, widened = _fill(model, mappings, kind_parts, src)
    dropped = {k: r for m in mappings.values() for k, r in m.dropped.items()}
    _check_accounting(src, used, dropped)
    metadata = _metadata(src, base, base_label, mappings, seeded, kept, seed, used, dropped, widened)
    tokenizer = src.tokenizer_json if src.tokenizer_json is not None else (base.tokenizer_json if base else None)
    from rtvla_edge.models.checkpoint import save_checkpoint

    save_checkpoint(output, model, config, metadata=metadata, tokenizer_json=tokenizer)
    return ImportResult(output, src, config, sorted(mappings), seeded, kept, used, dropped, widened, metadata,
                        model.eval())


def _target(src: Source, profile: str | None, into):
    """(config, base LoadedCheckpoint or None, label of where the architecture came from)."""
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.models.checkpoint import load_checkpoint

    if profile is not None and into is not None:
        raise WeightsImportError("pass --profile or --into, not both: --into's checkpoint carries its architecture")
    base = load_checkpoint(into) if into is not None else None
    if base is not None:
        config, label = base.config, f"checkpoint {into}"
    elif profile is not None:
        config, label = load_profile(profile).config, f"profile {profile}"
    else:
        config, label = load_profile(default_profile(src.kind)).config, f"profile {default_profile(src.kind)}"
    if src.decoder is None:
        return config, base, label
    language = None
    if src.tokenizer_json is not None:
        language = language_from_tokenizer(src.tokenizer_json, config.language.max_new_tokens)
    if base is None and profile is None:
        # No architecture named: the decoder is the source's, at its own dims and in its own ids.
        config, label = with_decoder(config, src.decoder, language), f"{label} with the source's decoder"
    else:
        check_decoder(src.decoder_fields, target_decoder(config), label, str(src.path))
        if language is not None:
            check_language(language, config.language, label, str(src.path))
    _check_ids_in_vocab(config, label, src)
    return config, base, label


def _check_ids_in_vocab(config: ModelConfig, label: str, src: Source) -> None:
    vocab = target_decoder(config).vocab_size
    ids = config.language.prompt_ids + config.language.stop_ids
    if max(ids, default=0) >= vocab:
        raise SourceConfigMismatchError(
            f"{label}: its commentary prompt/stop ids reach {max(ids)}, beyond the {vocab}-token vocabulary of "
            f"{src.path}, and the source has no ChatML tokenizer to derive them from; give a profile whose "
            f"[model.language] ids are in this vocabulary")


def _base_model(config: ModelConfig, base, seed: int, kind_parts: dict, imported: set[str]):
    """The model the import fills: BASE's weights, or seeded ones; with which parts are which."""
    from rtvla_edge.models import init_random

    others = [p for p in kind_parts if p not in imported]
    if base is None:
        return init_random(config, seed=seed), others, []
    previous = base.metadata.get("import", {})
    was_seeded = previous.get("seeded", [] if base.metadata.get("trained") else list(kind_parts))
    seeded = [p for p in others if p in was_seeded]
    return base.model, seeded, [p for p in others if p not in seeded]


def _fill(model, mappings: dict[str, KeyMapping], kind_parts: dict, src: Source) -> tuple[int, dict[str, int]]:
    """Check each mapped part covers exactly its keys with fitting shapes, then load it (fp32)."""
    import torch

    expected = model.state_dict()
    state = dict(expected)
    used, widened = 0, {}
    for part, mapping in mappings.items():
        if mapping.unmatched:
            raise SourceTensorError(
                f"{src.path}: {len(mapping.unmatched)} tensor(s) that no {src.format} rule maps onto the "
                f"{part}: {_where(src, mapping.unmatched)}")
        part_keys = {k for k in expected if k.startswith(kind_parts[part])}
        missing = sorted(part_keys - set(mapping.tensors))
        if missing:
            raise SourceTensorError(f"{src.path}: the {part} needs {len(missing)} tensor(s) the source lacks: "
                                    f"{_listed(missing)}")
        extra = sorted(set(mapping.tensors) - part_keys)
        if extra:
            sources = [s for k in extra for s in mapping.sources[k]]
            raise SourceTensorError(f"{src.path}: {len(extra)} tensor(s) do not fit the target's {part} "
                                    f"(a deeper or other model?): {_where(src, sources)}")
        for key, tensor in mapping.tensors.items():
            want = expected[key]
            if tuple(tensor.shape) != tuple(want.shape):
                raise SourceTensorError(
                    f"{src.path}: tensor {_where(src, mapping.sources[key])} has shape {tuple(tensor.shape)}, "
                    f"expected {tuple(want.shape)} for {key}")
            if tensor.dtype != want.dtype:
                stored = str(tensor.dtype).removeprefix("torch.")
                widened[stored] = widened.get(stored, 0) + 1
                tensor = tensor.to(want.dtype)
            if not bool(torch.isfinite(tensor).all()):
                raise SourceTensorError(f"{src.path}: tensor {_where(src, mapping.sources[key])} holds NaN/Inf")
            state[key] = tensor
        used += len({s for sources in mapping.sources.values() for s in sources})
    model.load_state_dict(state, strict=True)
    return used, widened


def _check_accounting(src: Source, used: int, dropped: dict) -> None:
    # Every source tensor is either used or dropped by name; a reader that forgot one is a bug here.
    if used + len(dropped) != src.tensor_count:
        raise WeightsImportError(f"{src.path}: {src.tensor_count} source tensors but {used} used and "
                                 f"{len(dropped)} dropped: the accounting does not add up")


def _metadata(src, base, base_label, mappings, seeded, kept, seed, used, dropped, widened) -> dict:
    record = {
        "source_format": src.format,
        "source": str(src.path),
        "files": dict(src.files),
        "architecture_from": base_label,
        "imported": sorted(mappings),
        "seeded": seeded,
        "seed": seed if seeded and base is None else None,
        "kept_from_into": kept,
        "tensors_used": used,
        "tensors_dropped": dict(dropped),
        "stored_as": dict(src.stored_as),
        "widened_to_fp32": dict(widened),
        "partly_initialised": bool(seeded),
        "notes": list(src.notes),
    }
    history = list(base.metadata.get("import_history", [])) if base is not None else []
    if base is not None and "import" in base.metadata:
        history.append(base.metadata["import"])
    meta = {"trained": not seeded, "import": record, "import_history": history}
    if base_label.startswith("profile ") and not base_label.endswith("decoder"):
        meta["profile"] = base_label.removeprefix("profile ")
    return meta


def _where(src: Source, keys) -> str:
    keys = list(keys)
    named = [f"{k} (in {src.tensor_files.get(k, src.path.name)})" for k in keys[:_LISTED]]
    return ", ".join(named) + (f", ... ({len(keys) - _LISTED} more)" if len(keys) > _LISTED else "")


def _listed(keys) -> str:
    keys = list(keys)
    return ", ".join(keys[:_LISTED]) + (f", ... ({len(keys) - _LISTED} more)" if len(keys) > _LISTED else "")
