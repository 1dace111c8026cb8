"""Torch files read as untrusted input: `torch.load(weights_only=True)` behind checks that turn every
way a file can fail into a typed error naming the file, what was expected and what was found
(design.md section 2): missing, a directory, empty, truncated, not a torch archive, a pickle that
asks for code, a dict of the wrong shape. Checkpoints (models.checkpoint) and published weights
(interchange) are both read here.
"""

from __future__ import annotations

import pickle
from pathlib import Path

from rtvla_edge.core.errors import (CheckpointError, CheckpointNotFoundError, CheckpointTruncatedError,
                                    NotACheckpointError, UnsafeCheckpointError)

_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's default (zip) serialisation
_PICKLE_PROTO = b"\x80"  # legacy torch.save and raw pickles start with the PROTO opcode
_MAX_LISTED = 10  # keys named in a mismatch message; the count is always given


def read_tensors(path) -> dict:
    """The tensors of a published torch file (timm's .pth, a .bin, SimLingo's pytorch_model.pt), read
    as untrusted input exactly as a checkpoint is: a bare state dict, or one under "state_dict",
    "model" or "module" (training scripts, DeepSpeed)."""
    import torch

    path = Path(path)
    obj = load_torch_file(path)
    for key in ("state_dict", "model", "module"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        found = type(obj).__name__ if not isinstance(obj, dict) else describe_values(obj)
        raise NotACheckpointError(f"weights {path}: expected a state dict (str -> tensor), found {found}")
    check_state_dict_types(path, obj)
    return obj


def load_torch_file(path: Path):
    """torch.load(weights_only=True), with every way a file can fail turned into a typed error."""
    import torch

    if not path.exists():
        raise CheckpointNotFoundError(f"checkpoint {path}: no such file (expected a .pt file written by "
                                      f"`rtvla-edge init`, training code or torch.save)")
    if path.is_dir():
        raise NotACheckpointError(f"checkpoint {path}: expected a file, found a directory")
    try:
        with path.open("rb") as f:
            head = f.read(8)
        size = path.stat().st_size
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path}: cannot read it ({exc.strerror})") from None
    if size == 0:
        raise CheckpointTruncatedError(f"checkpoint {path}: expected a torch archive, found an empty file "
                                       f"(0 bytes)")
    if _ZIP_MAGIC.startswith(head):  # a file shorter than the 4-byte zip magic, but its prefix
        raise CheckpointTruncatedError(f"checkpoint {path}: expected a torch archive, found only {size} bytes")
    if not (head.startswith(_ZIP_MAGIC) or head.startswith(_PICKLE_PROTO)):
        raise NotACheckpointError(
            f"checkpoint {path}: expected a torch archive (a zip starting with {_ZIP_MAGIC!r}, or a legacy "
            f"pickle), found a file starting with {head!r}"
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        message = str(exc)
        if "Weights only load failed" in message and ("nsupported" in message or "GLOBAL" in message):
            raise UnsafeCheckpointError(
                f"checkpoint {path}: expected only tensors and plain containers, found a pickle that asks "
                f"for code outside torch's weights-only allow-list ({_unsafe_reason(message)}); it was not "
                f"run. If you trust the file, re-save just its weights: "
                f"torch.save(torch.load(f, weights_only=False)['state_dict'], 'clean.pt')"
            ) from None
        raise CheckpointTruncatedError(
            f"checkpoint {path}: expected a torch archive, found an unreadable pickle ({_first_line(message)})"
        ) from None
    except (EOFError, OSError, RuntimeError, ValueError) as exc:
        # Truncation surfaces as any of these, depending on where the cut falls: an EOFError in a
        # legacy pickle, "failed finding central directory" or an OSError inside the zip reader.
        kind = "a truncated or corrupt zip archive" if head.startswith(_ZIP_MAGIC) else "a truncated pickle"
        raise CheckpointTruncatedError(
            f"checkpoint {path}: expected a complete torch archive, found {kind} of {size} bytes "
            f"({type(exc).__name__}: {_first_line(str(exc)) or 'end of file'})"
        ) from None


def _unsafe_reason(message: str) -> str:
    for line in message.splitlines():
        if "GLOBAL" in line or "nsupported" in line:
            return line.split(" Please use")[0].strip().removeprefix("WeightsUnpickler error: ")
    return "see torch.load's weights_only documentation"


def _first_line(text: str) -> str:
    return text.strip().splitlines()[0] if text.strip() else ""


def check_state_dict_types(path: Path, state_dict: dict) -> None:
    import torch

    bad = [k for k, v in state_dict.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise NotACheckpointError(
            f"checkpoint {path}: expected a state dict of str -> tensor, found {len(bad)} other entries: "
            f"{listed([repr(k) for k in bad])}"
        )


def listed(items: list[str]) -> str:
    shown = ", ".join(items[:_MAX_LISTED])
    return shown + (f", ... ({len(items) - _MAX_LISTED} more)" if len(items) > _MAX_LISTED else "")


def describe_values(obj: dict) -> str:
    import torch

    if not obj:
        return "no entries"
    tensors = sum(isinstance(v, torch.Tensor) for v in obj.values())
    others = sorted({type(v).__name__ for v in obj.values() if not isinstance(v, torch.Tensor)})
    if not tensors:
        return f"no tensors (values of type {', '.join(others)})"
    return f"{tensors} tensor(s) mixed with values of type {', '.join(others)}"
