"""Recorder dumps -> the (log, frame) items of a fleet explain job, each named by content, not by path.

A log's identity is its content hash, so a copied or renamed log is still the same log to a rerun:

    log_sha256 = sha256(log.json bytes || sha256(frame 0 bytes) || sha256(frame 1 bytes) || ...)

(frames in the order log.json lists them). The driver reads every frame once to compute it; each
item also carries its frame's own sha256, which the worker checks against the bytes it reads, so
a node of a cluster that sees another file at the same path fails that frame with a recorded
error instead of explaining the wrong picture.

Items are plain JSON-able dicts (Ray Data moves them as Arrow rows): the frame's metadata as the
log holds it, and where its image is. The frame is decoded by the worker, never by the driver.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtvla_edge.core.errors import InputError, LogFormatError
from rtvla_edge.core.untrusted import read_bounded
from rtvla_edge.runtime.log_reader import (
    MAX_LOG_BYTES,
    FrameBound,
    LoggedFrame,
    LogIndex,
    positions_in_spans,
    read_frame_bytes,
    read_log_index,
)
from rtvla_edge.runtime.manifest import read_manifest_bytes


@dataclass(frozen=True)
class PlannedLog:
    index: LogIndex
    sha256: str
    frame_sha256: list[str]  # per frame of index.frames
    selected: list[int]  # positions in index.frames to explain


def plan_log(directory: str | os.PathLike, spans: list[tuple[int, int]] | None = None,
             bound: FrameBound = FrameBound()) -> PlannedLog:
    """Check a log's index, hash its content and pick the frames in `spans` (all when None).

    Every entry is checked in full, spans or not: the log's identity hashes every frame file, each
    read only if it is a regular file within `bound.max_bytes`.
    """
    index = read_log_index(directory)
    digest = hashlib.sha256(read_bounded(index.index_file, MAX_LOG_BYTES, label=str(index.index_file),
                                         error=LogFormatError, kind="a recorder log"))
    frame_hashes = []
    for frame in index.frames:
        frame_hash = hashlib.sha256(read_frame_bytes(frame.image_file, frame.where, bound))
        frame_hashes.append(frame_hash.hexdigest())
        digest.update(frame_hash.digest())
    try:
        selected = positions_in_spans([f.frame_id for f in index.frames], spans)
    except InputError as exc:
        raise InputError(f"{directory}: {exc}") from None
    return PlannedLog(index, digest.hexdigest(), frame_hashes, selected)


def frame_item(log: PlannedLog, position: int) -> dict:
    """One frame of a planned log as the worker needs it (JSON-able)."""
    frame: LoggedFrame = log.index.frames[position]
    logged_path = frame.plan.get("path")
    return {
        "log": str(log.index.root),
        "log_sha256": log.sha256,
        "frame_index": position,
        "frame_id": frame.frame_id,
        "timestamp": frame.timestamp,
        "speed": frame.speed,
        "target_points": frame.target_points.tolist(),
        "logged_path": logged_path.tolist() if isinstance(logged_path, np.ndarray) else None,
        "image_file": str(frame.image_file),
        "image_sha256": log.frame_sha256[position],
        "where": frame.where,
    }


def result_key(log_sha256: str, frame_index: int, bundle_sha256: str, max_new_tokens: int | None) -> str:
    """What makes two result rows the same piece of work: this log, this frame, this bundle, these settings."""
    return f"{log_sha256}/{frame_index}/{bundle_sha256}/{max_new_tokens if max_new_tokens is not None else 'bundle'}"


def bundle_manifest_sha256(bundle_dir: str | os.PathLike) -> str:
    """sha256 of the bundle's manifest.json: it names (by sha256) every file the runtime opens."""
    return hashlib.sha256(read_manifest_bytes(Path(bundle_dir))).hexdigest()
