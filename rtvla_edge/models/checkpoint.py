"""The checkpoint contract (design.md section 2): write atomically, read as untrusted input.

Our format is a plain dict that `torch.load(..., weights_only=True)` can read:

    {"format": "rtvla-edge/checkpoint", "format_version": 1,
     "config": to_dict(config), "state_dict": {name: tensor},
     "metadata": {"rtvla_edge_version", "torch_version", "created", "trained", ...},
     "tokenizer_json": str}            # optional, Hugging Face `tokenizers` JSON

Also read, with a profile naming the architecture: a Lightning checkpoint
(`{"state_dict": {"model.<key>": tensor}, ...}`) and a bare state dict (`{name: tensor}`).

Every failure is a `CheckpointError` subclass whose message names the file, what was expected and
what was found. The checks run in the order a user would fix them: the file exists, it is a torch
archive, it holds no code, it is a dict of a known shape, its config is valid, its keys and shapes
match the architecture, its weights are finite (the file-level checks: `models.torch_files`).
"""

from __future__ import annotations

import datetime
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtvla_edge.core.config import ModelConfig, from_dict, to_dict
from rtvla_edge.core.errors import (
    CheckpointError,
    ConfigError,
    NonFiniteWeightsError,
    NotACheckpointError,
    StateDictMismatchError,
)
from rtvla_edge.models.torch_files import check_state_dict_types, describe_values, listed, load_torch_file

FORMAT = "rtvla-edge/checkpoint"
FORMAT_VERSION = 1
LIGHTNING_PREFIX = "model."
SOURCE_FORMATS = ("rtvla-edge", "lightning", "state_dict")



@dataclass
class LoadedCheckpoint:
    model: Any  # torch.nn.Module in eval mode, weights loaded
    config: ModelConfig
    metadata: dict
    source_format: str  # one of SOURCE_FORMATS
    path: Path
    tokenizer_json: str | None = field(default=None, repr=False)


# --- writing -------------------------------------------------------------------------------------
def save_checkpoint(path, model, config: ModelConfig, *, metadata: dict | None = None,
                    tokenizer_json: str | None = None) -> Path:
    """Write `model`'s weights and `config` to `path` atomically (temp file, fsync, rename).

    `metadata` is merged over the defaults (versions, creation time, `trained=False`); it must hold
    only plain values (str, int, float, bool, None, lists and dicts of them) so that a weights-only
    load can read it back.
    """
    path = Path(path)
    directory = path.parent
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint {path}: cannot write it, directory {directory} does not exist")
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path}: expected a file path, found a directory")
    meta = full_metadata(metadata)
    if not isinstance(meta["trained"], bool):
        raise TypeError(f"metadata['trained'] must be a bool, found {meta['trained']!r}")
    _check_plain(meta, "metadata")
    if tokenizer_json is not None and not isinstance(tokenizer_json, str):
        raise TypeError(f"tokenizer_json must be the JSON text, found {type(tokenizer_json).__name__}")

    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": to_dict(config),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "metadata": meta,
    }
    if tokenizer_json is not None:
        payload["tokenizer_json"] = tokenizer_json

    atomic_torch_save(path, payload)
    return path


def atomic_torch_save(path: Path, payload) -> None:
    """torch.save into a temp file beside `path`, fsync, rename: `path` is either the old file or the
    complete new one, never half of it.

    The temp file is created with mode 0666 less the umask, as `open()` would create `path` itself
    (tempfile.mkstemp forces 0600): a checkpoint holds no secret, and a team that shares one via a
    group umask of 002 should not have to chmod every file a run writes.
    """
    import torch

    directory = path.parent
    tmp_name = str(directory / f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
    try:
        fd = os.open(tmp_name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path}: cannot write in {directory} ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException as exc:
        Path(tmp_name).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise CheckpointError(f"checkpoint {path}: writing failed ({exc}); nothing was written") from None
        raise
    _fsync_dir(directory)


def init_checkpoint(profile: str, path, *, seed: int = 0, force: bool = False) -> LoadedCheckpoint:
    """A seeded random-init checkpoint of `profile` at `path` (metadata `trained=False`).

    The weights are `models.init_random`'s: torch's init after `torch.manual_seed(seed)`, with the
    language decoder drawn wide enough that greedy decoding of an untrained model is not one
    repeated token (so token parity checks mean something). The same profile and seed give the
    same weights (on the same torch version). Refuses to replace an existing file unless `force`.
    """
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.models import init_random

    path = Path(path)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**64:
        raise ConfigError(f"seed: expected an int in [0, 2**64), what torch.manual_seed takes, found {seed!r}")
    if path.exists() and not force:
        raise CheckpointError(f"checkpoint {path}: expected a new file, found an existing one; "
                              f"pass --force to replace it")
    prof = load_profile(profile)
    model = init_random(prof.config, seed=seed)  # torch.manual_seed(seed), then build_model
    metadata = full_metadata({"trained": False, "seed": seed, "profile": prof.name, "profile_source": prof.source})
    save_checkpoint(path, model, prof.config, metadata=metadata)
    return LoadedCheckpoint(model=model, config=prof.config, metadata=metadata, source_format="rtvla-edge",
                            path=path)


def full_metadata(metadata: dict | None = None) -> dict:
    """`metadata` over the defaults every checkpoint carries: versions, creation time, trained=False."""
    import torch

    import rtvla_edge

    meta = {
        "rtvla_edge_version": rtvla_edge.__version__,
        "torch_version": str(torch.__version__),  # a TorchVersion, which weights_only refuses
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "trained": False,
    }
    meta.update(metadata or {})
    return meta


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable; not possible on every platform (Windows), where it is a no-op.
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _check_plain(value: Any, where: str) -> None:
    # Exact types: subclasses (numpy.float64, torch's TorchVersion) pickle as globals that a
    # weights-only load refuses, so the checkpoint would not load back.
    if value is None or type(value) in (str, int, float, bool):
        return
    if type(value) in (list, tuple):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
        return
    if type(value) is dict:
        for key, item in value.items():
            if type(key) is not str:
                raise TypeError(f"{where}: keys must be str, found {key!r}")
            _check_plain(item, f"{where}[{key!r}]")
        return
    raise TypeError(f"{where}: expected plain values (str, int, float, bool, None, list, dict), "
                    f"found {type(value).__name__}")


# --- reading -------------------------------------------------------------------------------------
def load_checkpoint(path, profile: str | None = None) -> LoadedCheckpoint:
    """Read a checkpoint as untrusted input and return the model with its weights loaded.

    `profile` (a built-in name or a .toml path) names the architecture of a Lightning checkpoint or
    a bare state dict; for our own format, which carries its config, it must agree with that config.
    """
    path = Path(path)
    obj = load_torch_file(path)
    if not isinstance(obj, dict):
        raise NotACheckpointError(
            f"checkpoint {path}: expected a dict (an rtvla-edge checkpoint, a Lightning checkpoint or a "
            f"state dict), found a {type(obj).__name__}"
        )

    import torch

    tokenizer_json = None
    if "format" in obj:
        source = "rtvla-edge"
        config, state_dict, metadata, tokenizer_json = _read_ours(path, obj, profile)
    elif isinstance(obj.get("state_dict"), dict):
        source = "lightning"
        state_dict = {
            (k[len(LIGHTNING_PREFIX):] if isinstance(k, str) and k.startswith(LIGHTNING_PREFIX) else k): v
            for k, v in obj["state_dict"].items()
        }
        metadata = {k: obj[k] for k in ("epoch", "global_step", "pytorch-lightning_version")
                    if isinstance(obj.get(k), (str, int, float))}
        config = _config_from_profile(path, profile, "a Lightning checkpoint")
    elif obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        source = "state_dict"
        state_dict, metadata = obj, {}
        config = _config_from_profile(path, profile, "a bare state dict")
    else:
        raise NotACheckpointError(
            f"checkpoint {path}: expected an rtvla-edge checkpoint (a 'format' key), a Lightning "
            f"checkpoint (a 'state_dict' dict) or a state dict (tensor values); found a dict with keys "
            f"{listed(sorted(map(str, obj)))} and {describe_values(obj)}"
        )
    if profile is not None and source != "rtvla-edge":
        metadata = {**metadata, "profile": str(profile)}

    check_state_dict_types(path, state_dict)
    model = _load_into_model(path, config, state_dict)
    return LoadedCheckpoint(model=model, config=config, metadata=metadata, source_format=source,
                            path=path, tokenizer_json=tokenizer_json)


def _read_ours(path: Path, obj: dict, profile: str | None):
    if obj.get("format") != FORMAT:
        raise NotACheckpointError(f"checkpoint {path}: expected format {FORMAT!r}, found {obj.get('format')!r}")
    if obj.get("format_version") != FORMAT_VERSION:
        raise NotACheckpointError(
            f"checkpoint {path}: expected format_version {FORMAT_VERSION} (the one this rtvla-edge reads), "
            f"found {obj.get('format_version')!r}"
        )
    missing = [k for k in ("config", "state_dict", "metadata") if k not in obj]
    if missing:
        raise NotACheckpointError(f"checkpoint {path}: expected keys config, state_dict and metadata, "
                                  f"missing {missing}")
    if not isinstance(obj["state_dict"], dict) or not isinstance(obj["metadata"], dict):
        raise NotACheckpointError(
            f"checkpoint {path}: expected state_dict and metadata to be dicts, found "
            f"{type(obj['state_dict']).__name__} and {type(obj['metadata']).__name__}"
        )
    try:
        config = from_dict(obj["config"])
    except ConfigError as exc:
        raise ConfigError(f"checkpoint {path}: its model config is invalid: {exc}") from None
    if profile is not None:
        from rtvla_edge.core.profiles import load_profile

        prof = load_profile(profile)
        if prof.config != config:
            raise ConfigError(
                f"checkpoint {path} carries its own model config, and profile {profile!r} describes a "
                f"different architecture; drop --profile (it is only needed for Lightning checkpoints "
                f"and bare state dicts)"
            )
    tokenizer_json = obj.get("tokenizer_json")
    if tokenizer_json is not None and not isinstance(tokenizer_json, str):
        raise NotACheckpointError(f"checkpoint {path}: expected tokenizer_json to be a str, found "
                                  f"{type(tokenizer_json).__name__}")
    return config, obj["state_dict"], dict(obj["metadata"]), tokenizer_json


def _config_from_profile(path: Path, profile: str | None, what: str) -> ModelConfig:
    if profile is None:
        raise CheckpointError(
            f"checkpoint {path} is {what}, which does not say which architecture it holds: pass --profile "
            f"(a built-in name or a .toml path) to name it"
        )
    from rtvla_edge.core.profiles import load_profile

    return load_profile(profile).config  # an unknown profile raises UnknownProfileError


def _load_into_model(path: Path, config: ModelConfig, state_dict: dict):
    """Check keys, shapes and finiteness against the architecture, then load (strict).

    The checks run against a meta-device build (no memory, no random init), so a wrong file fails
    fast even for the 939M teacher; only a checkpoint that passes them pays for a real build, and
    that build skips the random init the load overwrites (`models.build_for_loading`). (Assigning
    the weights into the meta model itself would not do: both models have non-persistent buffers,
    RoPE tables and pixel statistics, that only their __init__ computes.)
    """
    import torch

    from rtvla_edge.models import build_for_loading, build_model

    with torch.device("meta"):
        expected = build_model(config).state_dict()  # names, shapes and dtypes; no storage
    unknown = sorted(set(state_dict) - set(expected))
    missing = sorted(set(expected) - set(state_dict))
    if unknown or missing:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s): {listed(missing)}")
        if unknown:
            parts.append(f"{len(unknown)} unknown key(s): {listed(unknown)}")
        raise StateDictMismatchError(
            f"checkpoint {path}: state dict does not match the {config.kind} architecture "
            f"({len(expected)} keys expected, {len(state_dict)} found); " + "; ".join(parts)
        )
    wrong = [f"{k} (expected {tuple(expected[k].shape)}, found {tuple(v.shape)})"
             for k, v in state_dict.items() if v.shape != expected[k].shape]
    if wrong:
        raise StateDictMismatchError(
            f"checkpoint {path}: {len(wrong)} tensor(s) have the wrong shape for the {config.kind} "
            f"architecture: {listed(wrong)}"
        )
    wrong_kind = [f"{k} (expected {expected[k].dtype}, found {v.dtype})" for k, v in state_dict.items()
                  if v.is_floating_point() != expected[k].is_floating_point()]
    if wrong_kind:
        raise StateDictMismatchError(f"checkpoint {path}: {len(wrong_kind)} tensor(s) have the wrong dtype: "
                                     f"{listed(wrong_kind)}")
    non_finite = []
    for k, v in state_dict.items():
        bad = _non_finite_count(v)
        if bad:
            non_finite.append(f"{k} ({bad} of {v.numel()} elements)")
    if non_finite:
        raise NonFiniteWeightsError(
            f"checkpoint {path}: expected finite weights, found NaN/Inf in {len(non_finite)} tensor(s): "
            f"{listed(non_finite)}"
        )
    # Floating tensors of another precision (a bf16 training checkpoint) become the model's dtype
    # (fp32, a lossless widening for bf16/fp16); that is the one conversion made. The loaded tensors
    # become the parameters (assign): no second copy of the weights, and no random init to overwrite.
    model = build_for_loading(config)
    model.load_state_dict({k: v.to(expected[k].dtype) for k, v in state_dict.items()}, strict=True, assign=True)
    return model.eval()


def _non_finite_count(tensor) -> int:
    """NaN/Inf elements of a tensor (0 for integer tensors).

    A tensor's sum is NaN or Inf whenever one element is, so one reduction clears a finite tensor
    (all of them, in a loadable checkpoint) without the temporaries of an element-wise test; only
    a non-finite sum, from a bad element or an overflowing sum of huge finite ones, pays for the count.
    """
    import torch

    if not tensor.is_floating_point() or bool(torch.isfinite(tensor.sum())):
        return 0
    return int((~torch.isfinite(tensor)).sum())


