"""Waypoint projection onto the front camera and the annotated frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtvla_edge.core.config import CameraConfig
from rtvla_edge.core.errors import InputError
from rtvla_edge.runtime.overlay import PATH_BGR, SPEED_BGR, Pinhole, annotate

CAMERA = CameraConfig()  # SimLingo's: 1024x512, FOV 110, at x=-1.5, z=2.0


def test_focal_length_comes_from_the_fov_and_the_image_width():
    pinhole = Pinhole.for_image(CAMERA, 1024, 512)
    assert pinhole.focal == pytest.approx(1024 / (2 * math.tan(math.radians(55))))
    assert Pinhole.for_image(CAMERA, 512, 256).focal == pytest.approx(pinhole.focal / 2)


def test_a_point_straight_ahead_lands_on_the_centre_column_below_the_horizon():
    pinhole = Pinhole.for_image(CAMERA, 1024, 512)
    pixels, visible = pinhole.project(np.array([[10.0, 0.0]]))
    assert visible.tolist() == [True]
    u, v = pixels[0]
    assert u == pytest.approx(512.0)
    assert v > 256.0
    # 11.5 m ahead of a camera 2 m up: v = H/2 + f * 2 / 11.5
    assert v == pytest.approx(256.0 + pinhole.focal * 2.0 / 11.5)


def test_farther_points_project_higher_and_right_points_to_the_right():
    pinhole = Pinhole.for_image(CAMERA, 1024, 512)
    pixels, _ = pinhole.project(np.array([[5.0, 0.0], [10.0, 0.0], [40.0, 0.0], [10.0, 2.0], [10.0, -2.0]]))
    rows = pixels[:3, 1]
    assert rows[0] > rows[1] > rows[2] > 256.0
    assert pixels[3, 0] > 512.0 > pixels[4, 0]


def test_points_behind_the_camera_or_not_finite_are_not_visible():
    pinhole = Pinhole.for_image(CAMERA, 1024, 512)
    pixels, visible = pinhole.project(np.array([[-1.5, 0.0], [-5.0, 1.0], [np.nan, 0.0], [3.0, 0.0]]))
    assert visible.tolist() == [False, False, False, True]
    assert np.isnan(pixels[:3]).all()


def test_annotate_draws_path_and_speed_waypoints_in_their_colours_on_a_copy():
    frame = np.zeros((512, 1024, 4), np.uint8)
    path = np.stack([np.arange(1.0, 21.0), np.zeros(20)], axis=1)
    speed_waypoints = np.stack([np.zeros(10), np.linspace(3.0, -3.0, 10)], axis=1) + [[8.0, 0.0]]
    image = annotate(frame, CAMERA, path=path, speed_waypoints=speed_waypoints, frame_id=7,
                     latency_ms=61.0, deadline_missed=True, speed_mps=4.2)
    assert image.shape == (512, 1024, 3) and image.dtype == np.uint8
    assert not frame.any()  # the input is left alone
    pixels = image.reshape(-1, 3)
    assert (pixels == PATH_BGR).all(axis=1).any()
    assert (pixels == SPEED_BGR).all(axis=1).any()
    assert image[:40, :200].any()  # the HUD


def test_annotate_survives_non_finite_waypoints():
    frame = np.zeros((64, 128, 3), np.uint8)
    bad = np.full((20, 2), np.nan)
    image = annotate(frame, CAMERA, path=bad, speed_waypoints=bad[:10], frame_id=0,
                     latency_ms=1.0, deadline_missed=False, speed_mps=0.0)
    assert image.shape == frame.shape


def test_annotate_rejects_a_non_image():
    with pytest.raises(InputError, match="frame"):
        annotate(np.zeros((4, 4), np.float32), CAMERA, path=np.zeros((1, 2)), speed_waypoints=np.zeros((3, 2)),
                 frame_id=0, latency_ms=0.0, deadline_missed=False, speed_mps=0.0)
