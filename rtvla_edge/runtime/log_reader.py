"""Reading a log that `Recorder.dump` wrote (the format is described in `runtime/recorder.py`), checked
against the format it claims: a malformed log is a LogFormatError naming the file and the field.

    read_log_index(dir, spans)   the index: every entry's frame id, the selected entries in full
    load_log(dir, spans, bound)  the same, with the selected frames decoded (offline explanation)
    read_frame_image(frame, bound) / decode_frame(data, ...)   one frame, its header checked first

Bounded work: `log.json` is at most MAX_LOG_BYTES; selecting frames (`--frames`) reads only each
entry's frame id before the selection, so only the selected entries are checked in full, have
their image path checked and, in `load_log`, their image read and decoded. A frame image is read
only when a regular file of at most `FrameBound.max_bytes`, and decoded only after its JPEG/PNG
header's size passed `FrameBound` (a few hundred bytes of JPEG can claim 60,000 x 60,000 pixels).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rtvla_edge.core.config import CameraConfig
from rtvla_edge.core.errors import InputError, LogFormatError
from rtvla_edge.core.image_header import read_image_header
from rtvla_edge.core.schema import (
    AnyOf,
    Bool,
    Int,
    List,
    Map,
    Node,
    Null,
    Number,
    Object,
    String,
    check,
)
from rtvla_edge.core.untrusted import contained, read_bounded, read_json
from rtvla_edge.runtime.recorder import (
    LOG_FILE,
    LOG_FORMAT,
    LOG_VERSION,
    LogEntry,
    PlanValue,
)

# 2.4 kB a frame as the recorder writes it (a path, speed waypoints, timings): 64 MiB is some 27,000
# frames, 23 minutes at 20 Hz, where the CARLA agent keeps 10 s and `drive --record` 2,000 frames.
MAX_LOG_BYTES = 64 << 20
# A frame is the camera's image, or footage of up to 4x its resolution (16x its pixels): the
# recorder stores what it is given, and `drive --record` keeps a video at its own size.
CAMERA_TOLERANCE = 16
MAX_FRAME_SIDE = 16384  # JPEG itself reaches 65,535; no camera of this project comes near this


@dataclass(frozen=True)
class FrameBound:
    """What a logged frame may claim before it is decoded, from the camera a bundle declares (by
    default SimLingo's 1024 x 512): at most CAMERA_TOLERANCE x its pixels, no side above
    MAX_FRAME_SIDE, and a file of at most 3 bytes a pixel plus 1 MiB (the raw pixels; neither JPEG
    nor PNG of a real image is larger)."""

    camera_width: int = CameraConfig.width
    camera_height: int = CameraConfig.height

    @classmethod
    def of(cls, camera: dict) -> "FrameBound":
        return cls(camera["width"], camera["height"])

    @property
    def max_pixels(self) -> int:
        return CAMERA_TOLERANCE * self.camera_width * self.camera_height

    @property
    def max_bytes(self) -> int:
        return 3 * self.max_pixels + (1 << 20)


class NumericArray(Node):
    """A non-empty rectangular nested list of numbers (any finite or not) or of booleans, never both:
    what the recorder writes for an array, and what numpy reads back without changing a value (numpy
    itself would turn [true, 2] into [1, 2] and [2**70] into an object array)."""

    expected = "a non-empty rectangular list of numbers, or of booleans"

    def check(self, value, path, refusal):
        try:
            leaves = np.array(value, dtype=object)  # numpy checks the nesting is rectangular
        except ValueError:
            refusal.wrong(path, self.expected, value)
        kinds = {type(leaf) for leaf in leaves.flat}
        if not isinstance(value, list) or leaves.size == 0 or not (kinds == {bool} or kinds <= {int, float}) \
                or (int in kinds and not -2**63 <= min(leaves.flat) <= max(leaves.flat) < 2**63):  # int64
            refusal.wrong(path, self.expected, value)


HEADER = Object({"format": String(), "version": Int(), "created": String(allow_empty=True),
                 "fps": Number(0.0, open_low=True), "jpeg_quality": Int(0, 101),
                 # Only the frame id before selecting: the rest of an entry is checked if it is selected.
                 "frames": List(Object({"frame_id": Int(0)}, extra=True))}, extra=True)
FRAME = Object({"frame_id": Int(0), "timestamp": Number(), "speed": Number(),
                "target_points": List(List(Number(), length=2), length=2),
                # arrays first: a plan is mostly arrays (path, speed waypoints)
                "plan": Map(AnyOf(NumericArray(), Number(finite=False), Bool(), String(allow_empty=True), Null())),
                "image": String()}, extra=True)


@dataclass(frozen=True)
class RecordedLog:
    entries: list[LogEntry]  # the selected frames, oldest first
    fps: float
    created: str
    jpeg_quality: int


def load_log(directory: str | os.PathLike, spans: list[tuple[int, int]] | None = None,
             bound: FrameBound = FrameBound()) -> RecordedLog:
    """Read a log written by `Recorder.dump`, its frames in `spans` (all when None) decoded."""
    index = read_log_index(directory, spans)
    entries = [LogEntry(frame_id=f.frame_id, timestamp=f.timestamp, speed=f.speed, target_points=f.target_points,
                        plan=f.plan, image=read_frame_image(f, bound)) for f in index.frames]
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
    frames: list[LoggedFrame]  # the selected entries (all when no spans were given), oldest first
    fps: float
    created: str
    jpeg_quality: int


def read_log_index(directory: str | os.PathLike, spans: list[tuple[int, int]] | None = None) -> LogIndex:
    """Check a log's index; the entries whose frame id lies in `spans` (all when None) in full, with
    their frame file inside the log and present."""
    root = Path(directory)
    log_file = root / LOG_FILE
    if not root.is_dir():
        raise LogFormatError(f"{root}: expected a log directory, found {'a file' if root.exists() else 'nothing'}")
    if not log_file.is_file():
        raise LogFormatError(f"{log_file}: missing; expected the log's index ({LOG_FORMAT})")
    header = read_json(log_file, MAX_LOG_BYTES, label=str(log_file), kind="a recorder log", error=LogFormatError)
    if not isinstance(header, dict):
        raise LogFormatError(f"{log_file}: expected a JSON object, found {type(header).__name__}")
    if header.get("format") != LOG_FORMAT:
        raise LogFormatError(f"{log_file}: format: expected {LOG_FORMAT!r}, found {header.get('format')!r}")
    version = header.get("version")
    if version != LOG_VERSION or isinstance(version, bool):
        raise LogFormatError(f"{log_file}: version: expected {LOG_VERSION} (the one this reader knows), found {version!r}")
    check(header, HEADER, label=str(log_file), error=LogFormatError)
    raw = header["frames"]
    chosen = positions_in_spans([entry["frame_id"] for entry in raw], spans)
    return LogIndex(root=root, index_file=log_file, frames=[_load_entry(root, log_file, i, raw[i]) for i in chosen],
                    fps=float(header["fps"]), created=header["created"], jpeg_quality=header["jpeg_quality"])


def positions_in_spans(frame_ids: list[int], spans: list[tuple[int, int]] | None) -> list[int]:
    """Positions of the frames whose id lies in a span (all when None), in log order; each span must
    match at least one frame (spans: (first, last) inclusive, `offline.explain.parse_frames`)."""
    if spans is None:
        return list(range(len(frame_ids)))
    held = f"frames {frame_ids[0]}-{frame_ids[-1]}" if frame_ids else "no frame"
    for first, last in spans:
        if not any(first <= i <= last for i in frame_ids):
            wanted = str(first) if first == last else f"{first}-{last}"
            raise InputError(f"--frames: no logged frame has id {wanted} (the log holds {held})")
    return [p for p, i in enumerate(frame_ids) if any(first <= i <= last for first, last in spans)]


def read_frame_image(frame: LoggedFrame, bound: FrameBound = FrameBound()) -> np.ndarray:
    """The frame's BGR image, from a file of at most `bound.max_bytes` whose header passed `bound`."""
    return decode_frame(read_frame_bytes(frame.image_file, frame.where, bound), frame.image_file, frame.where, bound)


def read_frame_bytes(path: Path, where: str, bound: FrameBound) -> bytes:
    """A frame file's bytes, read only when it is a regular file of at most `bound.max_bytes`."""
    return read_bounded(path, bound.max_bytes, label=f"{where}.image: {path}", error=LogFormatError,
                        kind="a frame image")


def decode_frame(data: bytes, path: Path, where: str, bound: FrameBound = FrameBound()) -> np.ndarray:
    """JPEG (or PNG) bytes of a logged frame -> (H, W, 3) uint8 BGR, once the size their header claims
    passed `bound`; a typed error if they do not, or do not decode to that size."""
    label = f"{where}.image: {path}"
    width, height = read_image_header(data, label=label, error=LogFormatError)[1:]
    if max(width, height) > MAX_FRAME_SIDE or width * height > bound.max_pixels:
        raise LogFormatError(
            f"{label}: its header claims {width:,} x {height:,} pixels; expected at most {bound.max_pixels:,} "
            f"pixels ({CAMERA_TOLERANCE}x the camera's {bound.camera_width} x {bound.camera_height}), no side "
            f"above {MAX_FRAME_SIDE:,}; refused before decoding")
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as exc:
        raise LogFormatError(f"{label} is not a readable JPEG image (nor PNG): {exc.err}") from None
    if image is None:
        raise LogFormatError(f"{label} is not a readable JPEG image (nor PNG): opencv could not decode it")
    if image.shape[:2] != (height, width):
        raise LogFormatError(f"{label} decoded to {image.shape[1]} x {image.shape[0]} pixels, its header "
                             f"claims {width} x {height}")
    return image


def _load_entry(root: Path, log_file: Path, index: int, raw: dict) -> LoggedFrame:
    where = f"{log_file}: frames[{index}]"
    check(raw, FRAME, label=str(log_file), error=LogFormatError, path=f"frames[{index}]")
    plan = {key: np.asarray(value) if isinstance(value, list) else value for key, value in raw["plan"].items()}
    name = raw["image"]
    contained(root, name, subject=f"{where}.image: {name!r}", folder=f"the log directory {root}",
              error=LogFormatError)
    image_file = root / name  # as the log names it: a fleet worker opens the same path
    if not image_file.exists():  # one that is no regular file is refused where it is read (read_frame_bytes)
        raise LogFormatError(f"{where}.image: {image_file} is missing; expected the frame's JPEG file")
    return LoggedFrame(frame_id=raw["frame_id"], timestamp=float(raw["timestamp"]), speed=float(raw["speed"]),
                       target_points=np.asarray(raw["target_points"], np.float64), plan=plan,
                       image_file=image_file, where=where)
