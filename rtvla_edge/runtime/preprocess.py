"""Raw camera frame -> the driving graph's `image` input, outside the graph.

    frame (H, W, 3|4) uint8 BGR/BGRA ─crop bottom─> (H - floor(H * f), W) ─cv2.resize INTER_CUBIC─>
        (h, w, 3|4) ─cvtColor BGR(A)2RGB─> (h, w, 3) uint8 RGB      (the graph normalises and transposes)

Crop and resize stay outside the graph: the frame size varies by camera, and ONNX `Resize` in
cubic mode does not reproduce OpenCV's INTER_CUBIC bit for bit, which a C++ integrator's OpenCV
would. Colour conversion runs after the resize, on 8x fewer pixels (a per-pixel channel permutation
commutes with a per-channel resize, so the result is the same). Buffers are allocated once per
frame size, not per frame.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from rtvla_edge.core.errors import InputError

INTERPOLATIONS = {"bicubic": cv2.INTER_CUBIC, "bilinear": cv2.INTER_LINEAR, "area": cv2.INTER_AREA}


def crop_rows(height: int, crop_bottom_fraction: float) -> int:
    """Rows kept after cutting the bonnet: SimLingo's 512 -> 359 for a 4.8/16 cut."""
    return height - math.floor(height * crop_bottom_fraction)


def describe(preprocess: dict) -> dict:
    """The manifest's reimplementable description of `Preprocessor` (and of the in-graph part)."""
    h, w = preprocess["resize_hw"]
    return {
        "input": "camera frame, uint8, HxWx3 BGR or HxWx4 BGRA (CARLA), row 0 at the top",
        "steps": [
            {"op": "crop", "keep_rows": f"[0, H - floor(H * {preprocess['crop_bottom_fraction']!r}))",
             "keep_cols": "all", "why": "cut the ego bonnet off the bottom"},
            {"op": "resize", "size_hw": [h, w], "interpolation": preprocess["interpolation"],
             "opencv": f"cv2.resize(crop, ({w}, {h}), interpolation=cv2.INTER_CUBIC)"},
            {"op": "convert_color", "to": "RGB", "opencv": "cv2.COLOR_BGR2RGB or cv2.COLOR_BGRA2RGB"},
            {"op": "batch", "layout": "NHWC", "dtype": "uint8"},
        ],
        "in_graph": [
            {"op": "cast", "to": "float32"},
            {"op": "normalize", "formula": "(x - 255 * mean) / (255 * std)",
             "mean": list(preprocess["mean"]), "std": list(preprocess["std"]), "channel_order": "RGB"},
            {"op": "transpose", "to": "NCHW"},
        ],
    }


class Preprocessor:
    """Turns raw frames into graph input; owns its output buffers (not thread-safe: one per thread)."""

    def __init__(self, preprocess: dict):
        self.crop_bottom_fraction = float(preprocess["crop_bottom_fraction"])
        self.out_h, self.out_w = (int(v) for v in preprocess["resize_hw"])
        self.interpolation = INTERPOLATIONS[preprocess["interpolation"]]
        self._resized: dict[int, np.ndarray] = {}  # channels -> (h, w, c) buffer
        self._rgb = np.empty((1, self.out_h, self.out_w, 3), dtype=np.uint8)

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        """(1, h, w, 3) uint8 RGB; the returned array is reused by the next call."""
        check_frame(frame)
        rows = crop_rows(frame.shape[0], self.crop_bottom_fraction)
        channels = frame.shape[2]
        resized = self._resized.get(channels)
        if resized is None:
            resized = self._resized[channels] = np.empty((self.out_h, self.out_w, channels), dtype=np.uint8)
        cv2.resize(frame[:rows], (self.out_w, self.out_h), dst=resized, interpolation=self.interpolation)
        code = cv2.COLOR_BGRA2RGB if channels == 4 else cv2.COLOR_BGR2RGB
        cv2.cvtColor(resized, code, dst=self._rgb[0])
        return self._rgb


def check_frame(frame) -> None:
    if not isinstance(frame, np.ndarray):
        raise InputError(f"frame: expected a numpy uint8 array (H, W, 3|4), found {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise InputError(f"frame: expected dtype uint8, found {frame.dtype}")
    if frame.ndim != 3 or frame.shape[2] not in (3, 4):
        raise InputError(f"frame: expected shape (H, W, 3) BGR or (H, W, 4) BGRA, found {frame.shape}")
    if frame.shape[0] < 2 or frame.shape[1] < 2:
        raise InputError(f"frame: expected at least 2x2 pixels, found an empty or degenerate {frame.shape}")
