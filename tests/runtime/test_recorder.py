"""The recorder's ring buffer and its on-disk log format."""

from __future__ import annotations

import json
import subprocess
import sys

from pathlib import Path

import numpy as np
import pytest

from rtvla_edge.core.errors import InputError, LogFormatError, LogWriteError
from rtvla_edge.runtime import recorder as recorder_module
from rtvla_edge.runtime.log_reader import load_log
from rtvla_edge.runtime.recorder import Recorder


def smooth_frame(shift: int = 0, height: int = 48, width: int = 64) -> np.ndarray:
    """A BGR gradient: JPEG keeps smooth images close to the original."""
    y, x = np.mgrid[0:height, 0:width]
    return np.stack([(x * 3 + shift) % 256, (y * 4 + shift) % 256, np.full_like(x, 128)], axis=2).astype(np.uint8)


def plan(i: int) -> dict:
    return {
        "path": np.arange(40, dtype=np.float32).reshape(20, 2) * 0.5 + i,
        "speed_waypoints": np.linspace(0.0, 10.0, 20).reshape(10, 2),
        "latency_ms": 31.25 + i,
        "deadline_missed": i % 2 == 1,
        "commentary": f"frame {i}",
    }


def record_frames(recorder: Recorder, count: int, frame: np.ndarray | None = None) -> None:
    for i in range(count):
        recorder.record(
            smooth_frame(i) if frame is None else frame,
            frame_id=i,
            timestamp=i / 20.0,
            speed=0.1 * i,
            target_points=np.array([[10.0 + i, -2.0], [30.0, 1.5]]),
            plan=plan(i),
        )


@pytest.mark.parametrize(
    "bound, expected",
    [({"max_frames": 37}, 37), ({"max_seconds": 2.5}, 50), ({"max_frames": 100, "max_seconds": 1.85}, 37)],
)
def test_bound_holds_over_a_long_run(bound, expected):
    recorder = Recorder(**bound, fps=20.0)
    frame = smooth_frame()
    record_frames(recorder, expected, frame)
    full = recorder.nbytes
    record_frames(recorder, 2000, frame)
    assert len(recorder) == recorder.max_frames == expected
    assert [e.frame_id for e in recorder.frames()] == list(range(2000 - expected, 2000))
    # The same frame and the same metadata sizes each time: memory stays exactly where it was.
    assert recorder.nbytes == full
    assert 0 < recorder.nbytes < expected * frame.nbytes  # JPEG frames are smaller than raw ones


def test_dump_and_load_round_trip(tmp_path):
    recorder = Recorder(max_frames=5, jpeg_quality=95)
    record_frames(recorder, 8)
    log = load_log(recorder.dump(tmp_path / "log"))
    assert log.fps == 20.0 and log.jpeg_quality == 95
    assert len(log.entries) == 5
    for live, entry, i in zip(recorder.frames(), log.entries, range(3, 8)):
        assert (entry.frame_id, entry.timestamp, entry.speed) == (i, i / 20.0, 0.1 * i)
        np.testing.assert_array_equal(entry.target_points, [[10.0 + i, -2.0], [30.0, 1.5]])
        assert entry.plan.keys() == plan(i).keys()
        for key, value in plan(i).items():
            if isinstance(value, np.ndarray):
                # float32 widened exactly to float64, in memory and on disk alike
                assert entry.plan[key].dtype == live.plan[key].dtype == np.float64
                np.testing.assert_array_equal(entry.plan[key], value)
            else:
                assert entry.plan[key] == live.plan[key] == value
        np.testing.assert_array_equal(entry.image, live.image)
        assert entry.image.shape == (48, 64, 3) and entry.image.dtype == np.uint8
        assert np.abs(entry.image.astype(int) - smooth_frame(i)).mean() < 3.0


def test_non_finite_plan_values_survive_the_round_trip(tmp_path):
    # A frame whose outputs went bad is the one worth keeping.
    recorder = Recorder(max_frames=1)
    recorder.record(smooth_frame(), frame_id=0, timestamp=0.0, speed=0.0,
                    target_points=np.zeros((2, 2)), plan={"path": np.array([[np.nan, np.inf]]), "latency_ms": float("inf")})
    entry = load_log(recorder.dump(tmp_path / "log")).entries[0]
    np.testing.assert_array_equal(entry.plan["path"], [[np.nan, np.inf]])
    assert entry.plan["latency_ms"] == float("inf")


def test_bgra_frames_are_recorded_as_bgr():
    bgr = smooth_frame()
    bgra = np.concatenate([bgr, np.full(bgr.shape[:2] + (1,), 7, np.uint8)], axis=2)
    recorder = Recorder(max_frames=1)
    recorder.record(bgra, frame_id=0, timestamp=0.0, speed=0.0, target_points=np.zeros((2, 2)), plan={})
    image = next(recorder.frames()).image
    assert image.shape == bgr.shape
    assert np.abs(image.astype(int) - bgr).mean() < 3.0


def test_dump_into_an_existing_empty_directory(tmp_path):
    (tmp_path / "log").mkdir()
    recorder = Recorder(max_frames=2)
    record_frames(recorder, 2)
    assert len(load_log(recorder.dump(tmp_path / "log")).entries) == 2


def test_dump_refuses_a_non_empty_target(tmp_path):
    target = tmp_path / "log"
    target.mkdir()
    (target / "keep.txt").write_text("someone else's")
    recorder = Recorder(max_frames=2)
    record_frames(recorder, 2)
    with pytest.raises(LogWriteError, match="not an empty directory"):
        recorder.dump(target)
    assert sorted(p.name for p in target.iterdir()) == ["keep.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log"]


def test_a_failed_dump_leaves_nothing_behind(tmp_path, monkeypatch):
    recorder = Recorder(max_frames=6)
    record_frames(recorder, 6)
    real_write = recorder_module._write_file
    calls = []

    def write_then_fail(path, data):
        calls.append(path)
        if len(calls) == 4:
            raise OSError(28, "No space left on device")
        real_write(path, data)

    monkeypatch.setattr(recorder_module, "_write_file", write_then_fail)
    with pytest.raises(LogWriteError, match="No space left on device"):
        recorder.dump(tmp_path / "incident" / "log")
    assert len(calls) == 4  # it did fail midway, after three frames were written
    assert list((tmp_path / "incident").iterdir()) == []  # no target, no half-written staging


def prepared_log(tmp_path, edit) -> Path:
    recorder = Recorder(max_frames=3)
    record_frames(recorder, 3)
    directory = recorder.dump(tmp_path / "log")
    header = json.loads((directory / "log.json").read_text())
    edit(directory, header)
    (directory / "log.json").write_text(json.dumps(header))
    return directory


def test_unknown_version_is_refused(tmp_path):
    directory = prepared_log(tmp_path, lambda d, h: h.update(version=2))
    with pytest.raises(LogFormatError) as info:
        load_log(directory)
    assert "log.json: version: expected 1" in str(info.value) and "found 2" in str(info.value)


def test_missing_frame_file_is_named(tmp_path):
    directory = prepared_log(tmp_path, lambda d, h: (d / "frames" / "000001.jpg").unlink())
    with pytest.raises(LogFormatError, match=r"frames\[1\]\.image: .*000001\.jpg is missing"):
        load_log(directory)


def test_an_unreadable_frame_is_named(tmp_path):
    directory = prepared_log(tmp_path, lambda d, h: (d / "frames" / "000000.jpg").write_bytes(b"not a jpeg"))
    with pytest.raises(LogFormatError, match=r"frames\[0\]\.image: .*000000\.jpg is not a readable JPEG"):
        load_log(directory)


def test_an_image_path_escaping_the_log_is_refused(tmp_path):
    def escape(directory, header):
        (tmp_path / "outside.jpg").write_bytes((directory / "frames" / "000000.jpg").read_bytes())
        header["frames"][2]["image"] = "../outside.jpg"

    with pytest.raises(LogFormatError, match=r"frames\[2\]\.image: '\.\./outside\.jpg' escapes the log directory"):
        load_log(prepared_log(tmp_path, escape))


def test_wrong_format_and_missing_index_are_refused(tmp_path):
    with pytest.raises(LogFormatError, match="format: expected 'rtvla-edge/log', found 'other'"):
        load_log(prepared_log(tmp_path, lambda d, h: h.update(format="other")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(LogFormatError, match="log.json: missing"):
        load_log(tmp_path / "empty")


@pytest.mark.parametrize(
    "change, message",
    [
        ({"frame": np.zeros((4, 4, 3), np.float32)}, "frame: expected dtype uint8, found float32"),
        ({"frame": np.zeros((4, 4), np.uint8)}, r"frame: expected shape \(H, W, 3\) BGR or \(H, W, 4\) BGRA, found \(4, 4\)"),
        ({"frame_id": -1}, "frame_id: expected an int >= 0, found -1"),
        ({"timestamp": float("nan")}, "timestamp: expected a finite number, found nan"),
        ({"target_points": np.zeros((3, 2))}, r"target_points: expected shape \(2, 2\), found \(3, 2\)"),
        ({"target_points": np.full((2, 2), np.inf)}, "target_points: expected finite values"),
        ({"plan": {"path": np.zeros((0, 2))}}, r"plan\['path'\]: expected a scalar or a non-empty array, found shape \(0, 2\)"),
        ({"plan": {"nested": {"a": 1}}}, r"plan\['nested'\]: expected None, a bool, number, string or numeric array"),
    ],
)
def test_bad_record_inputs_are_input_errors(change, message):
    arguments = dict(frame=smooth_frame(), frame_id=0, timestamp=0.0, speed=0.0, target_points=np.zeros((2, 2)), plan={})
    arguments.update(change)
    recorder = Recorder(max_frames=2)
    with pytest.raises(InputError, match=message):
        recorder.record(arguments.pop("frame"), **arguments)
    assert len(recorder) == 0 and recorder.nbytes == 0


def test_the_buffer_must_be_bounded():
    with pytest.raises(InputError, match="found neither"):
        Recorder()
    assert Recorder(max_seconds=0.29, fps=100.0).max_frames == 29


def test_recorder_imports_without_torch():
    code = "import sys; sys.modules['torch'] = None; import rtvla_edge.runtime.recorder"
    subprocess.run([sys.executable, "-c", code], check=True)
