"""`rtvla-edge drive`: a bundle's driving graph over a video or a folder of frames, open loop.

Every frame goes through `DrivingRunner.step` with a constant ego speed and fixed target points
(the car is told to follow the road ahead), so the output shows what the model plans for each
frame, not a closed-loop drive. Results: one record per frame (`on_frame`, and a JSON-lines file),
an annotated video (`overlay.annotate`), and a summary of the runner's timing.

`record`: also write a recorder dump (`runtime.recorder`), the input of `rtvla-edge explain`, so
fleet-style logs can be made from any footage. As on the car (`carla_agent`), the model then drives
on each frame's JPEG round trip, the pixels the log will give back, so explaining the log replays
its plans exactly (`replay_error_m` 0). The recorder is a bounded ring buffer: a longer input keeps
its last `record_max_frames` frames, and the summary says how many earlier ones it dropped.

Torch-free: numpy, opencv, onnxruntime and the runtime package only.
"""

from __future__ import annotations

import json
import os
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from rtvla_edge.core.config import CameraConfig
from rtvla_edge.core.errors import ImageFolderError, OutputWriteError, VideoReadError
from rtvla_edge.core.scenes import IMAGE_SUFFIXES
from rtvla_edge.runtime.carla_agent import JPEG_QUALITY, as_recorded
from rtvla_edge.runtime.driving import DrivingRunner, Plan, check_speed, check_target_points
from rtvla_edge.runtime.overlay import annotate
from rtvla_edge.runtime.recorder import Recorder

DEFAULT_SPEED_MPS = 5.0
DEFAULT_TARGET_POINTS = ((10.0, 0.0), (30.0, 0.0))  # straight ahead, ego frame (x forward, y right)
DEFAULT_FOLDER_FPS = 20.0  # CARLA's rate; a folder of frames has no rate of its own
VIDEO_FOURCC = "mp4v"
PROGRESS_EVERY = 100  # frames
DEFAULT_RECORD_FRAMES = 2000  # 100 s at 20 fps, ~0.3 GB of JPEGs at 1024 x 512


@dataclass
class FrameSource:
    """Frames read one at a time (a long video never sits in memory), named for the records."""

    description: str
    fps: float
    frames: Iterator[tuple[str, np.ndarray]]  # (name, BGR uint8)
    skipped: list[str]  # unreadable images in a folder, filled as `frames` is consumed


@dataclass(frozen=True)
class DriveSummary:
    frames: int
    skipped: list[str]
    seconds: float
    deadline_ms: float
    deadline_misses: int
    latency_ms: dict[str, float]  # p50, p90, p99, max, mean over the run
    inference_ms: dict[str, float]
    providers: list[str]  # onnxruntime providers the driving session runs on
    video: str | None
    jsonl: str | None
    log: str | None = None  # the recorder dump, when asked for
    log_dropped: int = 0  # frames older than the recorder's bound, not in the log


def open_frames(path: str | os.PathLike, fps: float | None = None) -> FrameSource:
    """A video file (anything cv2 decodes) or a folder of images, sorted by name."""
    path = Path(path)
    if path.is_dir():
        return _folder_frames(path, fps or DEFAULT_FOLDER_FPS)
    if not path.is_file():
        raise VideoReadError(f"INPUT {path}: expected a video file or a folder of images, found nothing")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise VideoReadError(f"INPUT {path}: not a video cv2 can open (and not a folder of images)")
    video_fps = capture.get(cv2.CAP_PROP_FPS)
    return FrameSource(f"video {path}", fps or (video_fps if video_fps > 0 else DEFAULT_FOLDER_FPS),
                       _video_frames(path, capture), [])


def _video_frames(path: Path, capture) -> Iterator[tuple[str, np.ndarray]]:
    index = 0
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            yield f"{path.name}#{index}", frame
            index += 1
    finally:
        capture.release()
    if index == 0:
        raise VideoReadError(f"INPUT {path}: opened, but holds no decodable frame")


def _folder_frames(directory: Path, fps: float) -> FrameSource:
    files = sorted(p for p in directory.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ImageFolderError(f"INPUT {directory}: expected images ({', '.join(IMAGE_SUFFIXES)}), found none")
    skipped: list[str] = []

    def frames() -> Iterator[tuple[str, np.ndarray]]:
        read = 0
        for file in files:
            frame = cv2.imread(str(file), cv2.IMREAD_COLOR)
            if frame is None:
                skipped.append(file.name)
                continue
            read += 1
            yield file.name, frame
        if read == 0:
            raise ImageFolderError(f"INPUT {directory}: expected a readable image, found {len(skipped)} "
                                   f"unreadable ({', '.join(skipped[:5])})")

    return FrameSource(f"folder {directory}", fps, frames(), skipped)


class AtomicOutput:
    """A file written under a hidden name next to `target` and renamed onto it on `commit`.

    The hidden name keeps the target's suffix: cv2.VideoWriter picks the container from it.
    """

    def __init__(self, target: str | os.PathLike, *, force: bool):
        self.target = Path(target)
        if self.target.is_dir():
            raise OutputWriteError(f"{self.target}: is a directory; expected a file path")
        if self.target.exists() and not force:
            raise OutputWriteError(f"{self.target}: exists; pass --force to replace it")
        if not self.target.parent.is_dir():
            raise OutputWriteError(f"{self.target}: its folder {self.target.parent} does not exist")
        self.partial = self.target.with_name(f".{self.target.stem}.partial-{uuid.uuid4().hex[:12]}{self.target.suffix}")

    def commit(self) -> None:
        try:
            os.replace(self.partial, self.target)
        except OSError as exc:
            raise OutputWriteError(f"{self.target}: could not be written ({exc})") from exc

    def discard(self) -> None:
        self.partial.unlink(missing_ok=True)


class VideoOutput:
    """An mp4v video opened at the first frame's size; later frames of another size are resized."""

    def __init__(self, target: str | os.PathLike, fps: float, *, force: bool):
        self.file = AtomicOutput(target, force=force)
        self.fps = fps
        self._writer = None
        self._size: tuple[int, int] | None = None  # (width, height)

    def write(self, image: np.ndarray) -> None:
        if self._writer is None:
            self._size = (image.shape[1], image.shape[0])
            self._writer = cv2.VideoWriter(str(self.file.partial), cv2.VideoWriter_fourcc(*VIDEO_FOURCC),
                                           self.fps, self._size)
            if not self._writer.isOpened():
                raise OutputWriteError(f"{self.file.target}: cv2 cannot write an {VIDEO_FOURCC} video there")
        if (image.shape[1], image.shape[0]) != self._size:
            image = cv2.resize(image, self._size, interpolation=cv2.INTER_AREA)
        self._writer.write(image)

    def close(self, *, commit: bool) -> None:
        if self._writer is not None:
            self._writer.release()
        if commit and self._writer is not None:
            self.file.commit()
        else:
            self.file.discard()


class JsonLinesOutput:
    def __init__(self, target: str | os.PathLike, *, force: bool):
        self.file = AtomicOutput(target, force=force)
        try:
            self._stream = open(self.file.partial, "w", encoding="utf-8")
        except OSError as exc:
            raise OutputWriteError(f"{self.file.target}: could not be written ({exc})") from exc

    def write(self, record: dict) -> None:
        try:
            self._stream.write(json.dumps(record) + "\n")
        except OSError as exc:
            raise OutputWriteError(f"{self.file.target}: could not be written ({exc})") from exc

    def close(self, *, commit: bool) -> None:
        self._stream.close()
        self.file.commit() if commit else self.file.discard()


def frame_record(index: int, name: str, plan: Plan, speed: float, target_points: np.ndarray) -> dict:
    """One frame's result as JSON-ready data (metres rounded to 0.1 mm, milliseconds to 1 us)."""
    return {
        "index": index,
        "source": name,
        "frame_id": plan.frame_id,
        "speed_mps": speed,
        "target_points": target_points.tolist(),
        "path": np.round(plan.path.astype(np.float64), 4).tolist(),
        "speed_waypoints": np.round(plan.speed_waypoints.astype(np.float64), 4).tolist(),
        "latency_ms": round(plan.latency_ms, 3),
        "inference_ms": round(plan.inference_ms, 3),
        "deadline_missed": plan.deadline_missed,
    }


def drive(input_path: str | os.PathLike, bundle_dir: str | os.PathLike, *, video: str | os.PathLike | None = None,
          jsonl: str | os.PathLike | None = None, force: bool = False, speed: float = DEFAULT_SPEED_MPS,
          target_points=DEFAULT_TARGET_POINTS, fps: float | None = None, providers: tuple[str, ...] = ("cpu",),
          allow_downgrade: bool = False, on_frame: Callable[[dict], None] | None = None,
          progress: Callable[[str], None] | None = None, record: str | os.PathLike | None = None,
          record_max_frames: int = DEFAULT_RECORD_FRAMES, trusted_keys=None) -> DriveSummary:
    """Run every frame of `input_path` through the bundle; write what was asked for.

    trusted_keys: Ed25519 public keys (`runtime.signature`); when given, a bundle not signed by one
    of them is refused before any frame runs.

    Outputs appear only when the whole input was processed: a failure leaves no partial file.
    """
    speed = check_speed(speed)  # before anything is opened: a bad argument fails fast
    target_points = check_target_points(np.asarray(target_points, dtype=np.float64))
    log_dir = Path(record) if record is not None else None  # `record` is reused below for each frame's record
    recorder = Recorder(max_frames=record_max_frames, jpeg_quality=JPEG_QUALITY) if log_dir is not None else None
    if log_dir is not None and log_dir.exists() and not (log_dir.is_dir() and not any(log_dir.iterdir())):
        raise OutputWriteError(f"--record {log_dir}: exists and is not an empty directory; a log is never overwritten")
    source = open_frames(input_path, fps)
    runner = DrivingRunner(bundle_dir, providers=providers, allow_downgrade=allow_downgrade, trusted_keys=trusted_keys)
    camera = CameraConfig(**runner.bundle.manifest["camera"])
    outputs: list[VideoOutput | JsonLinesOutput] = []
    video_out = jsonl_out = None
    committed = False
    start = time.perf_counter()
    try:
        if video is not None:
            video_out = VideoOutput(video, source.fps, force=force)
            outputs.append(video_out)
        if jsonl is not None:
            jsonl_out = JsonLinesOutput(jsonl, force=force)
            outputs.append(jsonl_out)
        if progress:
            progress(f"drive: {source.description} -> {video or 'no video'} ({source.fps:g} fps), "
                     f"speed {speed:g} m/s, target points {target_points.tolist()}")
        count = 0
        for count, (name, frame) in enumerate(source.frames, start=1):
            seen = as_recorded(frame) if recorder is not None else frame
            plan = runner.step(seen, speed, target_points)
            if recorder is not None:
                recorder.record(frame, frame_id=count - 1, timestamp=(count - 1) / source.fps, speed=speed,
                                target_points=target_points,
                                plan={"path": plan.path, "speed_waypoints": plan.speed_waypoints,
                                      "latency_ms": plan.latency_ms, "inference_ms": plan.inference_ms,
                                      "deadline_missed": plan.deadline_missed, "source": name})
            record = frame_record(count - 1, name, plan, speed, target_points)
            if jsonl_out:
                jsonl_out.write(record)
            if on_frame:
                on_frame(record)
            if video_out:
                video_out.write(annotate(frame, camera, path=plan.path, speed_waypoints=plan.speed_waypoints,
                                         frame_id=plan.frame_id, latency_ms=plan.latency_ms,
                                         deadline_missed=plan.deadline_missed, speed_mps=speed,
                                         target_points=target_points))
            if progress and count % PROGRESS_EVERY == 0:
                progress(f"drive: {count} frames, {count / (time.perf_counter() - start):.1f} frames/s")
        if recorder is not None:
            recorder.dump(log_dir)  # atomic, like the other outputs; before them, so a failed dump leaves none
        for output in outputs:
            output.close(commit=True)
        committed = True
    finally:
        if not committed:
            for output in outputs:
                output.close(commit=False)
    if progress and source.skipped:
        progress(f"drive: warning: skipped {len(source.skipped)} unreadable image(s): {', '.join(source.skipped[:5])}")
    stats = runner.stats()
    return DriveSummary(
        frames=count, skipped=list(source.skipped), seconds=time.perf_counter() - start,
        deadline_ms=stats.deadline_ms, deadline_misses=stats.deadline_misses,
        latency_ms=asdict(stats.latency), inference_ms=asdict(stats.inference),
        providers=list(runner.status.in_use),
        video=str(video) if video is not None else None, jsonl=str(jsonl) if jsonl is not None else None,
        log=str(log_dir) if log_dir is not None else None,
        log_dropped=max(0, count - len(recorder)) if recorder is not None else 0,
    )
