"""A single weights file as an import `Source`: a timm EVA-02 (-> the student's vision encoder) or
SimLingo's released `pytorch_model.pt` (-> the whole teacher), told apart by their keys."""

from __future__ import annotations

from pathlib import Path

from rtvla_edge.core.config import ModelConfig, StudentConfig, TeacherConfig
from rtvla_edge.core.errors import LoraMismatchError, SourceFormatError, WeightsImportError
from rtvla_edge.core.schema import Bool, Int, Number, Object, String, check, nullable
from rtvla_edge.core.untrusted import MAX_DEPTH, decode_text, read_bounded
from rtvla_edge.interchange.source import Source, require
from rtvla_edge.interchange.targets import check_values
from rtvla_edge.interchange.tensor_files import read_weights_file

SIMLINGO_PREFIXES = ("vision_model.image_encoder.model.", "language_model.model.base_model.model.")
SIMLINGO_BACKBONE = "OpenGVLab/InternVL2-1B"
MAX_HYDRA_BYTES = 1 << 20  # SimLingo's config.yaml is ~10 kB
# What import reads of it: the backbone, and the LoRA settings when the weights hold LoRA pairs.
HYDRA = Object({"model": Object({"language_model": Object(
    {"variant": String()}, {"lora": nullable(Bool()), "lora_r": nullable(Int(1)), "lora_alpha": nullable(Number())},
    extra=True)}, extra=True)}, extra=True)


def weights_file_source(path: Path) -> Source:
    weights = read_weights_file(path)
    keys = weights.tensors
    if any(k.startswith(SIMLINGO_PREFIXES) for k in keys):
        return _simlingo_source(path, weights)
    if "patch_embed.proj.weight" in keys and "cls_token" in keys and any(k.startswith("blocks.") for k in keys):
        return _timm_eva_source(path, weights)
    raise SourceFormatError(
        f"{path}: {len(keys)} tensors, but neither a timm EVA-02 state dict (patch_embed.proj.weight, cls_token, "
        f"blocks.*) nor SimLingo's (keys under {SIMLINGO_PREFIXES[0]}...); first keys: {sorted(keys)[:5]}")


def _timm_eva_source(path: Path, weights) -> Source:
    from rtvla_edge.models.eva02 import timm_eva02_key_mapping

    tensors = weights.tensors
    width = int(tensors["cls_token"].shape[-1])
    depth = len({k.split(".")[1] for k in tensors if k.startswith("blocks.")})
    fused = "blocks.0.attn.qkv.weight" in tensors
    sub_ln = "blocks.0.mlp.norm.weight" in tensors

    def mapping(target: ModelConfig, part: str):
        if not isinstance(target, StudentConfig):
            raise WeightsImportError(f"{path}: a timm EVA-02 fills the student's vision; the target is a {target.kind}")
        v = target.vision
        check_values([("cls_token width", width, "vision.width", v.width), ("blocks.* count", depth, "vision.depth", v.depth),
                      ("fused blocks.*.attn.qkv", fused, "vision.qkv_fused", v.qkv_fused),
                      ("blocks.*.mlp.norm (sub-LN)", sub_ln, "vision.sub_ln", v.sub_ln)], str(path), "the target's vision")
        return {"vision": timm_eva02_key_mapping(tensors, v, target.grid_hw).prefixed("vision.")}

    return Source(
        format="timm-eva02", path=path, kind="student", part="vision", parts=("vision",),
        description=f"timm EVA-02 ({width} wide, {depth} blocks, {'fused qkv' if fused else 'q/k/v'}), "
                    f"{len(tensors)} tensors",
        tensor_count=len(tensors), tensor_files=weights.tensor_files, map=mapping, files=weights.files,
        stored_as=weights.stored_as,
        notes=["heads are not stored in the weights: the target's vision.heads is taken as given",
               "pos_embed resampled bicubically to the target grid (timm's resample_abs_pos_embed)"],
    )


def _simlingo_source(path: Path, weights) -> Source:
    from rtvla_edge.models.teacher_keys import simlingo_teacher_state_dict

    config_path, hydra = read_hydra_config(path)
    llm = hydra["model"]["language_model"]
    backbone = llm["variant"]
    if backbone != SIMLINGO_BACKBONE:
        raise SourceFormatError(f"{config_path}: model.language_model.variant is {backbone!r}; import reads "
                                f"SimLingo on {SIMLINGO_BACKBONE!r}")
    has_lora = any(".lora_A." in k for k in weights.tensors)
    scale = 0.0
    if has_lora:
        r, alpha = llm.get("lora_r"), llm.get("lora_alpha")
        if not llm.get("lora") or not isinstance(r, int) or not isinstance(alpha, (int, float)) or r <= 0:
            raise SourceFormatError(f"{config_path}: the weights hold LoRA pairs, but model.language_model has "
                                    f"lora={llm.get('lora')!r}, lora_r={r!r}, lora_alpha={alpha!r}")
        scale = alpha / r

    def mapping(target: ModelConfig, part: str):
        if not isinstance(target, TeacherConfig):
            raise WeightsImportError(f"{path}: SimLingo's weights fill the teacher; the target is a {target.kind}")
        try:
            return simlingo_teacher_state_dict(weights.tensors, target, scale)
        except LoraMismatchError as exc:
            raise LoraMismatchError(f"{path}: {exc}") from None

    from rtvla_edge.core.paths import sha256_file

    notes = [f"Hydra config {config_path}: backbone {backbone}"]
    notes.append(f"LoRA merged as W + (alpha/r) B A, alpha/r = {llm.get('lora_alpha')}/{llm.get('lora_r')} = {scale:g}"
                 if has_lora else "no LoRA pairs in the weights")
    return Source(
        format="simlingo", path=path, kind="teacher", part="teacher", parts=("teacher",),
        description=f"SimLingo state dict ({len(weights.tensors)} tensors, backbone {backbone})",
        tensor_count=len(weights.tensors), tensor_files=weights.tensor_files, map=mapping,
        files={**weights.files, "config.yaml": sha256_file(config_path)}, stored_as=weights.stored_as, notes=notes,
    )


def read_hydra_config(weights_path: Path) -> tuple[Path, dict]:
    """SimLingo's Hydra config: `<run>/.hydra/config.yaml` for `<run>/checkpoints/epoch=N.ckpt/pytorch_model.pt`
    (three folders up from the file), or a config.yaml in that run folder itself."""
    run = weights_path.resolve().parents[2] if len(weights_path.resolve().parents) > 2 else weights_path.parent
    candidates = [run / ".hydra" / "config.yaml", run / "config.yaml"]
    found = next((p for p in candidates if p.is_file()), None)
    if found is None:
        raise SourceFormatError(f"{weights_path}: SimLingo's Hydra config is not where its release puts it; "
                                f"looked for {', '.join(map(str, candidates))}")
    data = read_yaml(found, MAX_HYDRA_BYTES)
    if not isinstance(data, dict):
        raise SourceFormatError(f"{found}: expected a mapping at the top, found {type(data).__name__}")
    check(data, HYDRA, label=str(found), error=SourceFormatError)
    return found, data


def read_yaml(path: Path, limit: int) -> object:
    """`yaml.safe_load` of a file of at most `limit` bytes, once its event stream shows no anchor or
    alias (a few hundred bytes of aliases expand to gigabytes: "billion laughs") and no nesting
    deeper than MAX_DEPTH (the composer recurses once per level). PyYAML's parser is a state machine,
    so walking its events costs no recursion."""
    yaml = require("yaml", "pyyaml")
    raw = read_bounded(path, limit, label=str(path), error=SourceFormatError, kind="a Hydra config")
    text = decode_text(raw, label=str(path), error=SourceFormatError)
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    depth = 0
    try:
        for event in yaml.parse(text, Loader=loader):
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                raise SourceFormatError(f"{path}: YAML anchors and aliases are refused (a config needs none, and "
                                        f"aliases can expand without bound), found one at {event.start_mark}")
            depth += isinstance(event, yaml.CollectionStartEvent) - isinstance(event, yaml.CollectionEndEvent)
            if depth > MAX_DEPTH:
                raise SourceFormatError(f"{path} nests too deeply to be a Hydra config (more than {MAX_DEPTH} "
                                        f"levels at {event.start_mark})")
        return yaml.load(text, Loader=loader)
    except yaml.YAMLError as exc:
        raise SourceFormatError(f"{path}: not readable YAML ({exc})") from None
    except ValueError as exc:  # an integer of more than 4,300 digits
        raise SourceFormatError(f"{path}: not readable YAML ({exc})") from None
