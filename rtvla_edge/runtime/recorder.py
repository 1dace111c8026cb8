"""A bounded ring buffer of recent observations, dumped to disk for offline explanation.

When something goes wrong on the road, the last few seconds (camera frames, ego state, the model's
outputs and timing) are dumped; offline explanation (paper Sec. 4.5) reads the dump with `load_log`
and runs the language branch on it, away from the real-time path. Frames are JPEG-encoded as they
are recorded, so the buffer holds the compressed bytes per frame rather than 1.5 MB of raw pixels.

Log format "rtvla-edge/log", version 1: a directory holding `log.json` and `frames/*.jpg`.

`log.json`:

| field          | type             | meaning                                                       |
|----------------|------------------|---------------------------------------------------------------|
| `format`       | str              | always `"rtvla-edge/log"`                                     |
| `version`      | int              | `1`; readers refuse a version they do not know                |
| `created`      | str              | ISO 8601 time of the dump, UTC                                |
| `fps`          | float            | nominal recording rate, frames per second                     |
| `jpeg_quality` | int              | quality the frames were encoded at (0-100)                    |
| `frames`       | list of objects  | one per recorded frame, oldest first (below)                  |

Each entry of `frames`:

| field           | type             | meaning                                                                   |
|-----------------|------------------|---------------------------------------------------------------------------|
| `frame_id`      | int              | the caller's frame counter                                                |
| `timestamp`     | float            | seconds, on the clock of whoever called `record`                          |
| `speed`         | float            | ego speed the model was given, m/s                                        |
| `target_points` | [[x, y], [x, y]] | route target points, metres, ego frame (x forward, y right)               |
| `plan`          | {name: value}    | the model's outputs and timing for this frame (below)                     |
| `image`         | str              | the frame's file, relative to the log, `/`-separated: `frames/000000.jpg` |

`plan` values are numbers, booleans, strings, null, or nested lists for arrays (for example
`path` (20, 2) m and `speed_waypoints` (10, 2) m in the ego frame, `latency_ms`,
`deadline_missed`). A non-finite number is written as `NaN` / `Infinity` / `-Infinity`, as Python's
`json` module does: a frame whose outputs went bad is exactly the one worth keeping.

`frames/NNNNNN.jpg`: the camera frame, BGR as the camera delivered it (an alpha channel dropped),
JPEG at `jpeg_quality`, numbered by position in the log (0 = oldest).

Loaded back (`runtime/log_reader.py`), arrays come back as numpy arrays of float64, int64 or bool (a float32 path is widened
to float64 when it is recorded, so live `frames()` and a loaded log agree value for value).
"""

from __future__ import annotations

import json
import numbers
import os
import shutil
import threading
import uuid
from collections import deque
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator, Union

import cv2
import numpy as np

from rtvla_edge.core.errors import InputError, LogWriteError
from rtvla_edge.runtime.checks import count, finite_number, finite_points, positive_number

LOG_FORMAT = "rtvla-edge/log"
LOG_VERSION = 1
LOG_FILE = "log.json"
FRAMES_DIR = "frames"

PlanValue = Union[None, bool, int, float, str, np.ndarray]


@dataclass(frozen=True)
class LogEntry:
    """One recorded frame: the decoded image and its metadata."""

    frame_id: int
    timestamp: float
    speed: float
    target_points: np.ndarray  # (2, 2) float64, metres, ego frame
    plan: dict[str, PlanValue]
    image: np.ndarray  # (H, W, 3) uint8 BGR, after a JPEG round trip


@dataclass(frozen=True)
class _Record:
    """What the ring buffer holds per frame: the JPEG bytes, not the pixels."""

    jpeg: bytes
    frame_id: int
    timestamp: float
    speed: float
    target_points: np.ndarray
    plan: dict[str, PlanValue]

    @property
    def nbytes(self) -> int:
        arrays = [v.nbytes for v in self.plan.values() if isinstance(v, np.ndarray)]
        return len(self.jpeg) + self.target_points.nbytes + sum(arrays)


class Recorder:
    """Keeps the most recent frames, at most `max_frames` or `max_seconds * fps`, whichever is fewer.

    `record` may run on the real-time thread while `dump` runs on another: both take a lock, and
    `dump` works on a snapshot, so recording goes on while the dump is written.
    """

    def __init__(
        self,
        max_frames: int | None = None,
        max_seconds: float | None = None,
        fps: float = 20.0,
        jpeg_quality: int = 95,
    ):
        self.fps = positive_number("fps", fps)
        quality_is_int = isinstance(jpeg_quality, numbers.Integral) and not isinstance(jpeg_quality, bool)
        if not quality_is_int or not 0 <= jpeg_quality <= 100:
            raise InputError(f"jpeg_quality: expected an int in [0, 100], found {jpeg_quality!r}")
        self.jpeg_quality = int(jpeg_quality)
        self.max_frames = _frame_bound(max_frames, max_seconds, self.fps)
        self._records: deque[_Record] = deque(maxlen=self.max_frames)
        self._nbytes = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._records)

    @property
    def nbytes(self) -> int:
        """Approximate memory held: encoded frames plus metadata arrays (not Python object overhead)."""
        return self._nbytes

    def record(
        self,
        frame: np.ndarray,
        *,
        frame_id: int,
        timestamp: float,
        speed: float,
        target_points: np.ndarray,
        plan: dict[str, object],
    ) -> None:
        """Add one observation; the oldest is dropped once the buffer is full."""
        record = _Record(
            jpeg=_encode_jpeg(frame, self.jpeg_quality),
            frame_id=count("frame_id", frame_id, minimum=0),
            timestamp=finite_number("timestamp", timestamp),
            speed=finite_number("speed", speed),
            target_points=finite_points("target_points", target_points, rows=2),
            plan=_plan(plan),
        )
        with self._lock:
            if len(self._records) == self.max_frames:
                self._nbytes -= self._records[0].nbytes
            self._records.append(record)
            self._nbytes += record.nbytes

    def frames(self) -> Iterator[LogEntry]:
        """The recorded frames, oldest first, decoded one at a time."""
        for record in self._snapshot():
            yield LogEntry(
                frame_id=record.frame_id,
                timestamp=record.timestamp,
                speed=record.speed,
                target_points=record.target_points.copy(),
                plan={k: v.copy() if isinstance(v, np.ndarray) else v for k, v in record.plan.items()},
                image=cv2.imdecode(np.frombuffer(record.jpeg, np.uint8), cv2.IMREAD_COLOR),
            )

    def dump(self, directory: str | os.PathLike) -> Path:
        """Write the buffer as a log directory (module docstring) and return its path.

        Atomic: everything is written into a hidden directory next to the target, then renamed onto
        it, so a failure (or a power cut) leaves either the whole log or no target at all. An
        existing empty directory is replaced; anything else already there is refused.
        """
        target = Path(directory)
        if target.exists() and not (target.is_dir() and not any(target.iterdir())):
            raise LogWriteError(f"{target}: exists and is not an empty directory; refusing to overwrite it")
        records = self._snapshot()
        staging = target.parent / f".{target.name}.partial-{uuid.uuid4().hex[:12]}"
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            staging.mkdir()
            _write_log(staging, records, fps=self.fps, jpeg_quality=self.jpeg_quality)
            os.replace(staging, target)  # POSIX rename: replaces an empty directory, fails on a full one
        except BaseException as exc:
            # Best effort: the original error is what the caller needs to see.
            shutil.rmtree(staging, ignore_errors=True)
            if isinstance(exc, OSError):
                raise LogWriteError(f"{target}: could not write the log: {exc}") from exc
            raise
        _fsync_directory(target.parent)  # makes the rename itself durable
        return target

    def _snapshot(self) -> list[_Record]:
        with self._lock:
            return list(self._records)


# --- writing ------------------------------------------------------------------------------------
def _write_log(staging: Path, records: list[_Record], *, fps: float, jpeg_quality: int) -> None:
    (staging / FRAMES_DIR).mkdir()
    frames = []
    for index, record in enumerate(records):
        image = f"{FRAMES_DIR}/{index:06d}.jpg"
        _write_file(staging / image, record.jpeg)
        frames.append({
            "frame_id": record.frame_id,
            "timestamp": record.timestamp,
            "speed": record.speed,
            "target_points": record.target_points.tolist(),
            "plan": {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in record.plan.items()},
            "image": image,
        })
    header = {
        "format": LOG_FORMAT,
        "version": LOG_VERSION,
        "created": datetime.now(timezone.utc).isoformat(),
        "fps": fps,
        "jpeg_quality": jpeg_quality,
        "frames": frames,
    }
    _write_file(staging / LOG_FILE, json.dumps(header, indent=1).encode("utf-8"))
    _fsync_directory(staging / FRAMES_DIR)
    _fsync_directory(staging)


def _write_file(path: Path, data: bytes) -> None:
    # fsync before the rename: a car may lose power right after the incident it is dumping.
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_directory(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# --- checking record() inputs -------------------------------------------------------------------
def _frame_bound(max_frames: int | None, max_seconds: float | None, fps: float) -> int:
    if max_frames is None and max_seconds is None:
        raise InputError("Recorder: expected max_frames or max_seconds (or both), found neither; the buffer must be bounded")
    bounds = []
    if max_frames is not None:
        if isinstance(max_frames, bool) or not isinstance(max_frames, numbers.Integral) or max_frames < 1:
            raise InputError(f"max_frames: expected an int >= 1, found {max_frames!r}")
        bounds.append(int(max_frames))
    if max_seconds is not None:
        # round(), not int(): 0.29 s * 100 fps is 28.999... and should keep 29 frames.
        frames = round(positive_number("max_seconds", max_seconds) * fps)
        if frames < 1:
            raise InputError(f"max_seconds: {max_seconds} s at {fps} fps holds no frame; expected at least 1 / fps")
        bounds.append(frames)
    return min(bounds)


def _encode_jpeg(frame: object, quality: int) -> bytes:
    if not isinstance(frame, np.ndarray):
        raise InputError(f"frame: expected a numpy array, found {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise InputError(f"frame: expected dtype uint8, found {frame.dtype}")
    if frame.ndim != 3 or frame.shape[2] not in (3, 4) or frame.shape[0] < 1 or frame.shape[1] < 1:
        raise InputError(f"frame: expected shape (H, W, 3) BGR or (H, W, 4) BGRA, found {frame.shape}")
    if frame.shape[2] == 4:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    ok, buffer = cv2.imencode(".jpg", np.ascontiguousarray(frame), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:  # e.g. a side longer than JPEG's 65535 pixels
        raise InputError(f"frame: JPEG encoding failed for shape {frame.shape}")
    return buffer.tobytes()


def _plan(plan: object) -> dict[str, PlanValue]:
    """A copy of `plan` in the types the log format can write back exactly."""
    if not isinstance(plan, dict):
        raise InputError(f"plan: expected a dict of name -> value, found {type(plan).__name__}")
    copied: dict[str, PlanValue] = {}
    for key, value in plan.items():
        if not isinstance(key, str) or not key:
            raise InputError(f"plan: expected non-empty string keys, found {key!r}")
        if isinstance(value, np.ndarray) and value.ndim == 0:
            value = value.item()  # a 0-d array is a scalar that went through numpy
        if value is None or isinstance(value, str):
            copied[key] = value
        elif isinstance(value, (bool, np.bool_)):
            copied[key] = bool(value)
        elif isinstance(value, numbers.Integral):
            copied[key] = int(value)
        elif isinstance(value, numbers.Real):
            copied[key] = float(value)  # non-finite allowed: see the module docstring
        else:
            copied[key] = _plan_array(key, value)
    return copied


def _plan_array(key: str, value: object) -> np.ndarray:
    try:
        array = np.asarray(value)
    except ValueError as exc:
        raise InputError(f"plan[{key!r}]: expected a rectangular array of numbers ({exc})") from exc
    if array.dtype.kind not in "biuf":
        raise InputError(
            f"plan[{key!r}]: expected None, a bool, number, string or numeric array, "
            f"found {type(value).__name__} of dtype {array.dtype}"
        )
    if array.size == 0:
        # An empty array's shape does not survive JSON ([] has no columns).
        raise InputError(f"plan[{key!r}]: expected a scalar or a non-empty array, found shape {array.shape}")
    widened = {"b": np.bool_, "i": np.int64, "u": np.int64, "f": np.float64}[array.dtype.kind]
    return array.astype(widened)
