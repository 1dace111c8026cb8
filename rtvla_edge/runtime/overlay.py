"""Draw the model's plan on the camera frame: waypoints projected through a pinhole, plus a HUD.

Frames (metres; the ego frame is the model's, left-handed like CARLA's: x forward, y right, z up):

    ego frame      origin at the ego vehicle on the ground, x forward, y right, z up
    camera         at (camera.x, camera.y, camera.z) in the ego frame (SimLingo: -1.5, 0, 2.0),
                   looking along +x, no roll/pitch/yaw
    image          u to the right, v down, principal point at (W / 2, H / 2) as CARLA's
                   intrinsics put it, focal f = W / (2 tan(fov / 2)) for both axes

A ground point (x, y, 0) at depth d = x - camera.x ahead of the camera lands at

    u = W / 2 + f * (y - camera.y) / d        v = H / 2 + f * camera.z / d

so a point straight ahead sits on the centre column, below the horizon (v > H / 2), and rises
towards the horizon as it moves away. The focal length comes from the FOV and the width of the
image being drawn on, so a frame resized from the camera's 1024x512 is annotated consistently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from rtvla_edge.core.config import CameraConfig
from rtvla_edge.core.errors import InputError

PATH_BGR = (0, 0, 255)  # red, as SimLingo's debug view draws the route
SPEED_BGR = (0, 255, 0)  # green
TARGET_BGR = (255, 0, 0)  # blue
HUD_BGR = (255, 255, 255)
ALERT_BGR = (0, 0, 255)

MIN_DEPTH_M = 0.1  # points closer to (or behind) the camera's image plane are not drawn
_PIXEL_LIMIT = 1 << 20  # keeps far-off-screen coordinates inside cv2's int32 drawing range


@dataclass(frozen=True)
class Pinhole:
    """The forward camera as a pinhole model for one image size."""

    width: int
    height: int
    focal: float  # pixels
    mount: tuple[float, float, float]  # camera position in the ego frame, metres

    @classmethod
    def for_image(cls, camera: CameraConfig, width: int, height: int) -> "Pinhole":
        if not 0.0 < camera.fov_deg < 180.0:
            raise InputError(f"camera.fov_deg: expected a field of view in (0, 180) degrees, found {camera.fov_deg}")
        focal = width / (2.0 * math.tan(math.radians(camera.fov_deg) / 2.0))
        return cls(width, height, focal, (camera.x, camera.y, camera.z))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame ground points (N, 2) -> pixel coordinates (N, 2) float and a (N,) visible mask.

        Visible means finite and at least MIN_DEPTH_M in front of the camera; it may still lie
        outside the image (cv2 clips what is drawn there).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        cam_x, cam_y, cam_z = self.mount
        depth = points[:, 0] - cam_x  # (N,)
        visible = np.isfinite(points).all(axis=1) & (depth >= MIN_DEPTH_M)
        safe_depth = np.where(visible, depth, 1.0)
        u = self.width / 2.0 + self.focal * (points[:, 1] - cam_y) / safe_depth
        v = self.height / 2.0 + self.focal * cam_z / safe_depth  # the ground is cam_z below the camera
        pixels = np.stack([u, v], axis=1)
        return np.where(visible[:, None], pixels, np.nan), visible


def draw_points(image: np.ndarray, pinhole: Pinhole, points: np.ndarray, colour: tuple[int, int, int], *,
                radius: int = 3, connect: bool = False) -> None:
    """Project ego-frame points onto `image` (in place): dots, joined by a polyline if `connect`."""
    pixels, visible = pinhole.project(points)
    drawable = np.clip(np.rint(pixels[visible]), -_PIXEL_LIMIT, _PIXEL_LIMIT).astype(np.int32)
    if connect and len(drawable) > 1:
        cv2.polylines(image, [drawable.reshape(-1, 1, 2)], False, colour, max(1, radius // 2), cv2.LINE_AA)
    for u, v in drawable:
        cv2.circle(image, (int(u), int(v)), radius, colour, -1, cv2.LINE_AA)


def draw_hud(image: np.ndarray, lines: list[tuple[str, tuple[int, int, int]]]) -> None:
    """Text lines at the top left (in place), on a dark band so they read on any scene."""
    scale = max(0.4, image.shape[1] / 1600.0)
    thickness = max(1, round(scale * 1.5))
    line_height = int(28 * scale) + 4
    band_width = max((cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)[0][0] for text, _ in lines),
                     default=0)
    cv2.rectangle(image, (0, 0), (band_width + 16, line_height * len(lines) + 8), (0, 0, 0), -1)
    for i, (text, colour) in enumerate(lines):
        origin = (8, line_height * (i + 1))
        cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)


def annotate(frame: np.ndarray, camera: CameraConfig, *, path: np.ndarray, speed_waypoints: np.ndarray,
             frame_id: int, latency_ms: float, deadline_missed: bool, speed_mps: float,
             target_points: np.ndarray | None = None) -> np.ndarray:
    """A BGR copy of `frame` (BGR or BGRA uint8) with the plan drawn on it and a HUD.

    path (N, 2) and speed_waypoints (M, 2) are in the ego frame (module docstring); target_points,
    when given, are drawn as larger blue dots.
    """
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] not in (3, 4):
        found = f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__
        raise InputError(f"frame: expected a uint8 (H, W, 3) BGR or (H, W, 4) BGRA array, found {found}")
    image = cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR) if frame.shape[2] == 4 else frame.copy()
    pinhole = Pinhole.for_image(camera, image.shape[1], image.shape[0])
    radius = max(2, image.shape[1] // 256)
    draw_points(image, pinhole, path, PATH_BGR, radius=radius, connect=True)
    draw_points(image, pinhole, speed_waypoints, SPEED_BGR, radius=radius)
    if target_points is not None:
        draw_points(image, pinhole, target_points, TARGET_BGR, radius=2 * radius)
    hud = [(f"frame {frame_id}", HUD_BGR),
           (f"speed {speed_mps:.1f} m/s", HUD_BGR),
           (f"latency {latency_ms:.1f} ms", ALERT_BGR if deadline_missed else HUD_BGR)]
    if deadline_missed:
        hud.append(("DEADLINE MISSED", ALERT_BGR))
    draw_hud(image, hud)
    return image
