"""Inputs for parity, profiling and demos: seeded synthetic driving scenes or a folder of frames.

A feed is a dict of numpy arrays, seeded per index (as Polygraphy's data loaders), so torch and
onnxruntime see byte-identical inputs and a report can be reproduced from its seed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from rtvla_edge.core.errors import ImageFolderError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


def synthetic_frame(seed: int, width: int = 1024, height: int = 512) -> np.ndarray:
    """A BGR camera frame with sky, road, lane markings, vehicles and a bonnet, drawn with OpenCV."""
    rng = np.random.default_rng(seed)
    frame = np.empty((height, width, 3), np.uint8)
    horizon = int(height * rng.uniform(0.38, 0.5))
    sky = np.linspace(rng.uniform(150, 230), rng.uniform(90, 160), horizon)[:, None, None]
    frame[:horizon] = (sky * np.array([1.0, 0.85, 0.7])).astype(np.uint8)  # BGR: bluish
    frame[horizon:] = np.array(rng.integers(60, 110, 3), np.uint8)  # ground
    centre = width / 2 + rng.uniform(-0.15, 0.15) * width
    vanish = (int(centre + rng.uniform(-80, 80)), horizon)
    road = np.array([[vanish[0] - 8, horizon], [vanish[0] + 8, horizon], [width * 0.95, height], [width * 0.05, height]], np.int32)
    cv2.fillConvexPoly(frame, road, tuple(int(c) for c in rng.integers(40, 70, 3)))
    for lane in (-0.33, 0.33):
        bottom = (int(width / 2 + lane * width * 0.9), height)
        cv2.line(frame, vanish, bottom, (220, 220, 220), thickness=max(2, width // 200))
    for _ in range(rng.integers(0, 4)):
        depth = rng.uniform(0.1, 0.9)
        y = int(horizon + depth * (height - horizon) * 0.8)
        w = int(20 + depth * width * 0.25)
        x = int(vanish[0] + rng.uniform(-1, 1) * depth * width * 0.35 - w / 2)
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.rectangle(frame, (x, y - int(w * 0.6)), (x + w, y), color, thickness=-1)
        cv2.rectangle(frame, (x + w // 8, y - int(w * 0.55)), (x + w - w // 8, y - int(w * 0.35)), (40, 30, 30), -1)
    if rng.random() < 0.5:  # a traffic light
        x, y = int(rng.uniform(0.1, 0.9) * width), int(horizon * rng.uniform(0.3, 0.8))
        cv2.rectangle(frame, (x, y), (x + 14, y + 40), (20, 20, 20), -1)
        cv2.circle(frame, (x + 7, y + (8 if rng.random() < 0.5 else 32)), 5, (0, 0, 255) if rng.random() < 0.5 else (0, 255, 0), -1)
    bonnet_top = int(height * (1 - rng.uniform(0.2, 0.3)))
    cv2.ellipse(frame, (width // 2, height + 40), (int(width * 0.6), height - bonnet_top + 40), 0, 180, 360, (30, 30, 35), -1)
    noise = rng.normal(0, 4, frame.shape)
    return np.clip(frame + noise, 0, 255).astype(np.uint8)


def ego_state(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """speed (1,) m/s in [0, 15) and two target points (2, 2) m ahead in the ego frame."""
    rng = np.random.default_rng(seed + 1_000_003)
    speed = np.array([rng.uniform(0, 15)], np.float32)
    first = np.array([rng.uniform(5, 25), rng.uniform(-6, 6)], np.float32)
    second = first + np.array([rng.uniform(5, 25), rng.uniform(-8, 8)], np.float32)
    return speed, np.stack([first, second])


def read_image_folder(directory: str | Path) -> list[tuple[str, np.ndarray]]:
    """(name, BGR frame) for every readable image in `directory`, sorted by name."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ImageFolderError(f"--images {directory}: expected a folder of images, found {'a file' if directory.exists() else 'nothing'}")
    frames, skipped = [], []
    for path in sorted(directory.iterdir()):
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        frame = cv2.imread(str(path), cv2.IMREAD_COLOR)
        (frames.append((path.name, frame)) if frame is not None else skipped.append(path.name))
    if not frames:
        found = f"{len(skipped)} unreadable ({', '.join(skipped[:5])})" if skipped else "none"
        raise ImageFolderError(
            f"--images {directory}: expected readable images ({', '.join(IMAGE_SUFFIXES)}), found {found}"
        )
    return frames


def scene_feeds(samples: int, camera_hw: tuple[int, int], images: str | Path | None = None) -> Iterator[dict]:
    """`samples` feeds of {name, frame (H, W, 3) BGR, speed (1,), target_points (2, 2)}.

    With `images`, frames come from the folder (cycled if there are fewer than `samples`); ego
    state is always seeded by index.
    """
    folder = read_image_folder(images) if images is not None else None
    for i in range(samples):
        speed, target_points = ego_state(i)
        if folder is not None:
            name, frame = folder[i % len(folder)]
        else:
            name, frame = f"synthetic-{i}", synthetic_frame(i, width=camera_hw[1], height=camera_hw[0])
        yield {"name": name, "frame": frame, "speed": speed, "target_points": target_points}
