"""Calibration feeds for the driving graph: seeded synthetic scenes or a folder of real frames.

    frames (synthetic_frame(seed + i), or the folder's first N readable images by name)
        --Preprocessor (the runtime's own)--> image (1, h, w, 3) uint8 RGB
    ego_state(seed + i) -------------------> speed (1, 1), target_points (1, 2, 2) float32

Frames go through the runtime's `Preprocessor`, so the activation ranges a calibrator sees are
those of the frames a car feeds. The default seed is far from parity's seeds (0..N-1): a recipe is
then judged on scenes it was not calibrated on.

A folder the user names is never replaced by synthetic scenes: one with no readable image, or with
fewer readable images than the samples asked for, is a `CalibrationError` (cycling a few frames
would make N samples of calibration out of three pictures while the recipe claims N).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np

from rtvla_edge.core.config import to_dict
from rtvla_edge.core.errors import CalibrationError, InputError
from rtvla_edge.core.scenes import IMAGE_SUFFIXES, ego_state, synthetic_frame
from rtvla_edge.runtime.preprocess import Preprocessor

CALIBRATION_SEED = 10_000


def calibration_feeds(source, *, images_dir: str | Path | None, samples: int,
                      seed: int = CALIBRATION_SEED) -> list[dict[str, np.ndarray]]:
    """`samples` driving-graph feeds of one frame each: {image, speed, target_points}.

    source: a bundle manifest (dict) or a student config (with `.preprocess` and `.camera`).
    """
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise InputError(f"calibration samples: expected an integer >= 1, found {samples!r}")
    preprocess, (height, width) = _preprocess_and_camera(source)
    frames = (_folder_frames(Path(images_dir), samples) if images_dir is not None
              else (synthetic_frame(seed + i, width=width, height=height) for i in range(samples)))
    preprocessor = Preprocessor(preprocess)
    feeds = []
    for i, frame in enumerate(frames):
        speed, target_points = ego_state(seed + i)
        feeds.append({
            "image": preprocessor(frame).copy(),  # the preprocessor reuses its buffer
            "speed": speed.reshape(1, 1),
            "target_points": target_points[None],
        })
    return feeds


def calibration_source(feeds: list[dict[str, np.ndarray]], *, images_dir: str | Path | None,
                       seed: int = CALIBRATION_SEED) -> dict:
    """What the manifest records: where the feeds came from and a hash of their bytes, in order."""
    digest = hashlib.sha256()
    for feed in feeds:
        for name in sorted(feed):
            digest.update(name.encode())
            digest.update(np.ascontiguousarray(feed[name]).tobytes())
    source = {"kind": "synthetic" if images_dir is None else "image-folder", "samples": len(feeds),
              "seed": seed, "sha256": digest.hexdigest()}
    if images_dir is not None:
        source["folder"] = str(images_dir)
    return source


def _preprocess_and_camera(source) -> tuple[dict, tuple[int, int]]:
    if isinstance(source, dict):
        try:
            return source["model"]["config"]["preprocess"], (source["camera"]["height"], source["camera"]["width"])
        except (KeyError, TypeError) as exc:
            raise InputError(f"calibration source: expected a bundle manifest with model.config.preprocess "
                             f"and camera, found a dict missing {exc}") from None
    if hasattr(source, "preprocess") and hasattr(source, "camera"):
        return to_dict(source.preprocess), (source.camera.height, source.camera.width)
    raise InputError(f"calibration source: expected a bundle manifest (dict) or a student config, "
                     f"found {type(source).__name__}")


def _folder_frames(directory: Path, samples: int) -> list[np.ndarray]:
    """The first `samples` readable images of `directory` by name; reads no more than it needs."""
    flag = "--calibrate-images"
    if not directory.is_dir():
        found = "a file" if directory.exists() else "nothing"
        raise CalibrationError(f"{flag} {directory}: expected a folder of images, found {found}")
    frames, unreadable = [], []
    for path in sorted(p for p in directory.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        frame = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if frame is None:
            unreadable.append(path.name)
            continue
        frames.append(frame)
        if len(frames) == samples:
            return frames
    skipped = f"; unreadable: {', '.join(unreadable[:5])}{' ...' if len(unreadable) > 5 else ''}" if unreadable else ""
    if not frames:
        raise CalibrationError(f"{flag} {directory}: expected readable images ({', '.join(IMAGE_SUFFIXES)}), "
                               f"found none{skipped}")
    raise CalibrationError(f"{flag} {directory}: expected at least {samples} readable images for "
                           f"{samples} calibration samples, found {len(frames)}{skipped} "
                           f"(lower --calibration-samples or add frames)")


class Calibration:
    """Calibration feeds, made once and only when a graph needs them."""

    def __init__(self, manifest: dict, images_dir, samples: int):
        self.manifest, self.images_dir, self.samples = manifest, images_dir, samples
        self._feeds = None
        if images_dir is not None:  # a bad folder fails before minutes of work, not after
            self.feeds()

    def feeds(self) -> list:
        if self._feeds is None:
            self._feeds = calibration_feeds(self.manifest, images_dir=self.images_dir, samples=self.samples)
        return self._feeds

    def source(self) -> dict:
        return calibration_source(self.feeds(), images_dir=self.images_dir)
