"""The training state written next to a distilled checkpoint, `<ckpt>.state`, for resumption.

    {"format": "rtvla-edge/distill-state", "format_version": 1, "stage": "1" | "2" | "onpolicy",
     "step": int (steps done in that stage), "projections": phi state dict,
     "optimizer": the stage's optimiser state dict, "options": the run's options (plain values)}

The student's weights live in the checkpoint itself, which `export` reads as it is. The state is
written first and the checkpoint second, each atomically, and both record (stage, step): a resume
refuses a pair whose records disagree (a crash between the two writes) rather than mixing them.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch

from rtvla_edge.core.errors import CheckpointError, CheckpointNotFoundError, NotACheckpointError
from rtvla_edge.models.checkpoint import atomic_torch_save

FORMAT = "rtvla-edge/distill-state"
FORMAT_VERSION = 1


def state_path(checkpoint) -> Path:
    return Path(f"{checkpoint}.state")


def save_state(path: Path, stage: str, step: int, projections, optimizer, options: dict) -> None:
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "stage": stage, "step": step,
               "projections": projections.state_dict(), "optimizer": optimizer.state_dict(), "options": options}
    atomic_torch_save(path, payload)


def load_state(path: Path) -> dict:
    """Read a state file as untrusted input (weights only); typed errors name the file."""
    if not path.is_file():
        raise CheckpointNotFoundError(f"training state {path}: no such file; --resume needs the .state file "
                                      f"that `rtvla-edge distill` writes next to its checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, EOFError, OSError, RuntimeError, ValueError) as exc:
        reason = (str(exc).strip().splitlines() or ["end of file"])[0]
        raise NotACheckpointError(f"training state {path}: unreadable ({type(exc).__name__}: {reason})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("format_version") != FORMAT_VERSION:
        raise NotACheckpointError(f"training state {path}: expected format {FORMAT!r} version {FORMAT_VERSION}")
    missing = [k for k in ("stage", "step", "projections", "optimizer", "options") if k not in state]
    if missing:
        raise NotACheckpointError(f"training state {path}: missing keys {missing}")
    return state


def check_matches(state: dict, metadata: dict, path: Path, checkpoint: Path) -> None:
    found = (metadata.get("stage"), metadata.get("step"))
    if found != (state["stage"], state["step"]):
        raise CheckpointError(
            f"training state {path} is at stage {state['stage']} step {state['step']}, checkpoint {checkpoint} at "
            f"stage {found[0]} step {found[1]}: they were not written by the same save (interrupted?); "
            f"restore a matching pair or start a new run"
        )
