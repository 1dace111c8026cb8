"""Reading a log that `Recorder.dump` wrote (the format is described in `runtime/recorder.py`), checked
against the format it claims: a malformed log is a LogFormatError naming the field and the file.

    load_log(dir)            every frame decoded (offline explanation)
    read_log_index(dir)      the index only, frames not decoded (a fleet job planning its work)
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rtvla_edge.core.errors import LogFormatError
from rtvla_edge.runtime.recorder import LOG_FILE, LOG_FORMAT, LOG_VERSION, LogEntry, PlanValue


@dataclass(frozen=True)
class RecordedLog:
    entries: list[LogEntry]  # oldest first
    fps: float
    created: str
    jpeg_quality: int


def load_log(directory: str | os.PathLike) -> RecordedLog:
    """Read a log written by `Recorder.dump`, checking it against the format it claims."""
    index = read_log_index(directory)
    entries = [LogEntry(frame_id=f.frame_id, timestamp=f.timestamp, speed=f.speed, target_points=f.target_points,
                        plan=f.plan, image=read_frame_image(f)) for f in index.frames]
    return RecordedLog(entries=entries, fps=index.fps, created=index.created, jpeg_quality=index.jpeg_quality)


@dataclass(frozen=True)
class LoggedFrame:
    """One frame's entry in a log, its image not yet decoded (`read_frame_image`)."""

    frame_id: int
    timestamp: float
    speed: float
    target_points: np.ndarray  # (2, 2) float64
    plan: dict[str, PlanValue]
    image_file: Path  # inside the log directory, checked to exist
    where: str  # "<log.json>: frames[i]", for messages


@dataclass(frozen=True)
class LogIndex:
    """A log's `log.json`, checked, without decoding any frame: what a fleet job needs to plan work."""

    root: Path
    index_file: Path
    frames: list[LoggedFrame]  # oldest first
    fps: float
    created: str
    jpeg_quality: int


def read_log_index(directory: str | os.PathLike) -> LogIndex:
    """Check a log's index and that every frame file it names lies inside the log and exists."""
    root = Path(directory)
    log_file = root / LOG_FILE
    if not root.is_dir():
        raise LogFormatError(f"{root}: expected a log directory, found {'a file' if root.exists() else 'nothing'}")
    if not log_file.is_file():
        raise LogFormatError(f"{log_file}: missing; expected the log's index ({LOG_FORMAT})")
    try:
        header = json.loads(log_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LogFormatError(f"{log_file}: not readable JSON ({exc})") from exc
    if not isinstance(header, dict):
        raise LogFormatError(f"{log_file}: expected a JSON object, found {type(header).__name__}")
    if header.get("format") != LOG_FORMAT:
        raise LogFormatError(f"{log_file}: format: expected {LOG_FORMAT!r}, found {header.get('format')!r}")
    version = header.get("version")
    if version != LOG_VERSION or isinstance(version, bool):
        raise LogFormatError(f"{log_file}: version: expected {LOG_VERSION} (the one this reader knows), found {version!r}")
    fps = _field(header, "fps", (int, float), log_file)
    created = _field(header, "created", str, log_file)
    jpeg_quality = _field(header, "jpeg_quality", int, log_file)
    frames = _field(header, "frames", list, log_file)
    entries = [_load_entry(root, log_file, i, raw) for i, raw in enumerate(frames)]
    return LogIndex(root=root, index_file=log_file, frames=entries, fps=float(fps), created=created,
                    jpeg_quality=jpeg_quality)


def read_frame_image(frame: LoggedFrame) -> np.ndarray:
    """The frame's BGR image, decoded from its JPEG file."""
    return decode_frame(frame.image_file.read_bytes(), frame.image_file, frame.where)


def decode_frame(data: bytes, path: Path, where: str) -> np.ndarray:
    """JPEG bytes of a logged frame -> (H, W, 3) uint8 BGR; a typed error if they do not decode."""
    array = np.frombuffer(data, np.uint8)
    image = cv2.imdecode(array, cv2.IMREAD_COLOR) if array.size else None
    if image is None:
        raise LogFormatError(f"{where}.image: {path} is not a readable JPEG image")
    return image


def _load_entry(root: Path, log_file: Path, index: int, raw: object) -> LoggedFrame:
    where = f"{log_file}: frames[{index}]"
    if not isinstance(raw, dict):
        raise LogFormatError(f"{where}: expected an object, found {type(raw).__name__}")
    frame_id = _field(raw, "frame_id", int, where)
    timestamp = _field(raw, "timestamp", (int, float), where)
    speed = _field(raw, "speed", (int, float), where)
    plan_raw = _field(raw, "plan", dict, where)
    image_name = _field(raw, "image", str, where)
    try:
        target_points = np.asarray(_field(raw, "target_points", list, where), dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise LogFormatError(f"{where}.target_points: expected [[x, y], [x, y]] numbers ({exc})") from exc
    if target_points.shape != (2, 2):
        raise LogFormatError(f"{where}.target_points: expected shape (2, 2), found {target_points.shape}")

    plan = {}
    for key, value in plan_raw.items():
        if isinstance(value, list):
            try:
                value = np.asarray(value) if value else None
            except ValueError:  # ragged
                value = None
            if value is None or value.dtype.kind not in "biuf":
                raise LogFormatError(f"{where}.plan.{key}: expected a non-empty rectangular list of numbers")
        elif value is not None and not isinstance(value, (bool, int, float, str)):
            raise LogFormatError(
                f"{where}.plan.{key}: expected a number, bool, string, null or list, found {type(value).__name__}"
            )
        plan[key] = value

    return LoggedFrame(
        frame_id=frame_id,
        timestamp=float(timestamp),
        speed=float(speed),
        target_points=target_points,
        plan=plan,
        image_file=_image_file(root, image_name, where),
        where=where,
    )


def _image_file(root: Path, name: str, where: str) -> Path:
    path = root / name
    resolved_root = root.resolve()
    if Path(name).is_absolute() or not path.resolve().is_relative_to(resolved_root):
        raise LogFormatError(f"{where}.image: {name!r} escapes the log directory {root}; expected a path inside it")
    if not path.is_file():
        raise LogFormatError(f"{where}.image: {path} is missing; expected the frame's JPEG file")
    return path


def _field(obj: dict, name: str, types: type | tuple[type, ...], where: object):
    if name not in obj:
        raise LogFormatError(f"{where}: missing field {name!r}")
    value = obj[name]
    # bool is an int to Python, never to this format.
    if isinstance(value, bool) or not isinstance(value, types):
        expected = " or ".join(t.__name__ for t in (types if isinstance(types, tuple) else (types,)))
        raise LogFormatError(f"{where}: field {name!r}: expected {expected}, found {value!r:.60}")
    return value
