"""`rtvla-edge drive`: folders and videos in, an annotated mp4 and per-frame JSON lines out."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, EXIT_USAGE, main
from rtvla_edge.core.errors import ImageFolderError, OutputWriteError, VideoReadError
from rtvla_edge.core.scenes import synthetic_frame
from rtvla_edge.offline.drive import drive

FRAMES = 5
WIDTH, HEIGHT = 256, 128  # any size drives; small keeps the test fast


@pytest.fixture(scope="module")
def frame_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("frames")
    for i in range(FRAMES):
        cv2.imwrite(str(folder / f"{i:03d}.png"), synthetic_frame(i, width=WIDTH, height=HEIGHT))
    (folder / "notes.txt").write_text("not a frame")  # ignored: not an image suffix
    return folder


def run(*args):
    return CliRunner().invoke(main, ["drive", *map(str, args)])


def read_video(path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    assert capture.isOpened()
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            return frames
        frames.append(frame)


def test_a_folder_becomes_an_annotated_video_and_json_lines(frame_folder, tiny_bundle, tmp_path):
    video, jsonl = tmp_path / "annotated.mp4", tmp_path / "plans.jsonl"
    result = run(frame_folder, "--bundle", tiny_bundle, "-o", video, "--jsonl", jsonl, "--json", "--speed", 3.5)
    assert result.exit_code == EXIT_OK, result.output
    records = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["source"] for r in records] == [f"{i:03d}.png" for i in range(FRAMES)]
    assert [r["frame_id"] for r in records] == list(range(FRAMES))
    first = records[0]
    assert np.array(first["path"]).shape == (20, 2) and np.array(first["speed_waypoints"]).shape == (10, 2)
    assert first["speed_mps"] == 3.5 and first["target_points"] == [[10.0, 0.0], [30.0, 0.0]]
    assert [json.loads(line) for line in jsonl.read_text().splitlines()] == records
    frames = read_video(video)
    assert len(frames) == FRAMES and frames[0].shape == (HEIGHT, WIDTH, 3)
    assert "drive: 5 frames" in result.stderr and "latency p50" in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["annotated.mp4", "plans.jsonl"]  # no partial files


def test_a_video_drives_frame_by_frame_with_text_lines(frame_folder, tiny_bundle, tmp_path):
    video = tmp_path / "in.mp4"
    assert run(frame_folder, "--bundle", tiny_bundle, "-o", video).exit_code == EXIT_OK
    result = run(video, "--bundle", tiny_bundle, "--target-points", "8,-1,20,-3")
    assert result.exit_code == EXIT_OK, result.output
    lines = result.stdout.splitlines()
    assert len(lines) == FRAMES and lines[0].startswith("in.mp4#0: frame 0, ")


def test_library_summary(frame_folder, tiny_bundle):
    seen = []
    summary = drive(frame_folder, tiny_bundle, on_frame=seen.append)
    assert summary.frames == len(seen) == FRAMES and summary.skipped == []
    assert summary.video is None and summary.providers == ["CPUExecutionProvider"]
    assert set(summary.latency_ms) == {"p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms"}


def test_unreadable_images_are_skipped_with_a_warning(frame_folder, tiny_bundle, tmp_path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    (folder / "a.png").write_bytes((frame_folder / "000.png").read_bytes())
    (folder / "b.png").write_bytes(b"not a png")
    summary = drive(folder, tiny_bundle)
    assert summary.frames == 1 and summary.skipped == ["b.png"]


def missing_file(folder):
    return folder / "missing.mp4"


def not_a_video(folder):
    (folder / "clip.mp4").write_bytes(b"no video here")
    return folder / "clip.mp4"


def folder_of_broken_images(folder):
    (folder / "bad.png").write_bytes(b"broken")
    return folder


def empty_folder(folder):
    return folder


@pytest.mark.parametrize("make_input, error, match", [
    (missing_file, VideoReadError, "found nothing"),
    (not_a_video, VideoReadError, "not a video"),
    (folder_of_broken_images, ImageFolderError, "1 unreadable"),
    (empty_folder, ImageFolderError, "found none"),
])
def test_unreadable_input_is_a_typed_error_and_leaves_no_output(tiny_bundle, tmp_path, make_input, error, match):
    source = tmp_path / "in"
    source.mkdir()
    target = tmp_path / "out.mp4"
    with pytest.raises(error, match=match):
        drive(make_input(source), tiny_bundle, video=target)
    assert not target.exists() and not list(tmp_path.glob(".out*"))
    result = run(make_input(source), "--bundle", tiny_bundle)
    assert result.exit_code == EXIT_ERROR and result.stderr.splitlines()[-1].startswith("error: INPUT")


def test_outputs_that_cannot_be_written_are_refused_before_driving(frame_folder, tiny_bundle, tmp_path):
    existing = tmp_path / "taken.mp4"
    existing.write_bytes(b"keep me")
    with pytest.raises(OutputWriteError, match="--force"):
        drive(frame_folder, tiny_bundle, video=existing)
    assert existing.read_bytes() == b"keep me"
    with pytest.raises(OutputWriteError, match="does not exist"):
        drive(frame_folder, tiny_bundle, jsonl=tmp_path / "no" / "such" / "plans.jsonl")
    result = run(frame_folder, "--bundle", tiny_bundle, "-o", existing, "--force")
    assert result.exit_code == EXIT_OK, result.output
    assert len(read_video(existing)) == FRAMES


def test_bad_arguments(frame_folder, tiny_bundle):
    assert run(frame_folder, "--bundle", tiny_bundle, "--target-points", "1,2,3").exit_code == EXIT_USAGE
    result = run(frame_folder, "--bundle", tiny_bundle, "--speed", -1)
    assert result.exit_code == EXIT_ERROR and "speed" in result.stderr


def test_drive_and_explain_import_without_torch_or_onnx():
    code = "import sys; sys.modules['torch'] = sys.modules['onnx'] = None; import rtvla_edge.offline.drive, rtvla_edge.offline.explain"
    subprocess.run([sys.executable, "-c", code], check=True)
