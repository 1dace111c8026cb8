"""Post-hoc explanation: a recorder dump explained offline gives exactly the online commentary."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, EXIT_USAGE, main
from rtvla_edge.core.errors import InputError, LogFormatError
from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.offline.explain import explain_frame, explain_log, parse_frames
from rtvla_edge.runtime.carla_agent import as_recorded
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.log_reader import load_log
from rtvla_edge.runtime.recorder import Recorder

FRAMES = 4
MAX_TOKENS = 6
FIRST_ID = 100  # logged ids are the caller's counter, not positions in the log


def camera_frames() -> list[np.ndarray]:
    """CARLA-style BGRA frames, small so the test is fast (the runner takes any size)."""
    frames = []
    for i in range(FRAMES):
        bgr = synthetic_frame(i, width=256, height=128)
        frames.append(np.concatenate([bgr, np.full(bgr.shape[:2] + (1,), 255, np.uint8)], axis=2))
    return frames


@pytest.fixture(scope="module")
def online(tiny_bundle):
    runner = DrivingRunner(tiny_bundle, warmup=0)
    return runner, LanguageRunner(runner.bundle)


@pytest.fixture(scope="module")
def recorded(tiny_bundle, online, tmp_path_factory):
    """A dump recorded as the CARLA agent records: the model drives on the JPEG round trip of the
    frame, the recorder stores the frame itself (so its JPEG decodes to what the model saw)."""
    runner, _ = online
    recorder = Recorder(max_frames=FRAMES, jpeg_quality=95)
    inputs = []
    for i, frame in enumerate(camera_frames()):
        speed, target_points = ego_state(i)
        seen = as_recorded(frame)
        plan = runner.step(seen, float(speed[0]), target_points)
        recorder.record(frame, frame_id=FIRST_ID + i, timestamp=i / 20.0, speed=float(speed[0]),
                        target_points=target_points, plan={"path": plan.path, "latency_ms": plan.latency_ms})
        inputs.append((seen, float(speed[0]), target_points))
    return recorder.dump(tmp_path_factory.mktemp("explain") / "log"), inputs


def run(*args):
    return CliRunner().invoke(main, ["explain", *map(str, args)])


def test_offline_from_the_dump_equals_online_token_for_token(recorded, tiny_bundle, online):
    log_dir, inputs = recorded
    runner, language = online
    result = run(log_dir, "--bundle", tiny_bundle, "--max-tokens", MAX_TOKENS, "--json")
    assert result.exit_code == EXIT_OK, result.output
    offline = json.loads(result.stdout)["frames"]
    assert [f["frame_id"] for f in offline] == [FIRST_ID + i for i in range(FRAMES)]

    online_tokens = [explain_frame(runner, language, seen, speed, tps, max_new_tokens=MAX_TOKENS).tokens
                     for seen, speed, tps in inputs]
    assert [f["tokens"] for f in offline] == online_tokens
    assert len({tuple(t) for t in online_tokens}) > 1  # the frames really differ in what they say
    assert all(f["replay_error_m"] == 0.0 for f in offline)  # the graph saw the same pixels again
    assert all(isinstance(f["text"], str) for f in offline)  # the tiny bundle ships a tokenizer


def test_the_log_decodes_to_the_pixels_the_model_saw(recorded, online):
    log_dir, inputs = recorded
    runner, _ = online
    for entry, (seen, speed, tps) in zip(load_log(log_dir).entries, inputs):
        assert np.array_equal(entry.image, seen)
        logged = runner.step(entry.image, entry.speed, entry.target_points, keep_visual_tokens=True)
        live = runner.step(seen, speed, tps, keep_visual_tokens=True)
        assert np.array_equal(logged.visual_tokens, live.visual_tokens)


def test_frames_selects_logged_ids(recorded, tiny_bundle):
    log_dir, _ = recorded
    result = run(log_dir, "--bundle", tiny_bundle, "--max-tokens", 2, "--frames", "100,102-103", "--json")
    assert result.exit_code == EXIT_OK, result.output
    assert [f["frame_id"] for f in json.loads(result.stdout)["frames"]] == [100, 102, 103]
    text = run(log_dir, "--bundle", tiny_bundle, "--max-tokens", 2, "--frames", "101")
    assert text.exit_code == EXIT_OK, text.output
    assert text.stdout.startswith("frame 101  t=0.050 s") and "tokens (" in text.stdout


def test_frames_outside_the_log_or_malformed(recorded, tiny_bundle):
    log_dir, _ = recorded
    missing = run(log_dir, "--bundle", tiny_bundle, "--frames", "7")
    assert missing.exit_code == EXIT_ERROR and "holds frames 100-103" in missing.stderr
    for spec in ("3-1", "a", "1,,2"):
        assert run(log_dir, "--bundle", tiny_bundle, "--frames", spec).exit_code == EXIT_USAGE


def test_parse_frames():
    assert parse_frames("3,5,10-12") == [(3, 3), (5, 5), (10, 12)]
    assert parse_frames(" 7 - 9 ") == [(7, 9)]
    with pytest.raises(InputError, match="ends before it starts"):
        parse_frames("12-10")


def test_a_bad_log_is_a_log_format_error(tmp_path, tiny_bundle):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(LogFormatError, match="log.json"):
        explain_log(empty, tiny_bundle)
    result = run(empty, "--bundle", tiny_bundle)
    assert result.exit_code == EXIT_ERROR and result.stderr.startswith("error: ") and "log.json" in result.stderr

    future = tmp_path / "future"
    future.mkdir()
    (future / "log.json").write_text(json.dumps({"format": "rtvla-edge/log", "version": 99}))
    result = run(future, "--bundle", tiny_bundle)
    assert result.exit_code == EXIT_ERROR and "version" in result.stderr


def test_max_new_tokens_is_checked(recorded, tiny_bundle):
    with pytest.raises(InputError, match="max_new_tokens"):
        explain_log(recorded[0], tiny_bundle, max_new_tokens=0)


def test_a_decompression_bomb_in_a_log_is_refused_before_decoding(recorded, tiny_bundle, tmp_path):
    """A few hundred bytes of JPEG claiming 60,000 x 60,000 pixels (10.8 GB as BGR): exit 1, a typed
    error naming the frame and the bound, no traceback, nothing decoded."""
    import shutil
    import struct

    log = shutil.copytree(recorded[0], tmp_path / "log")
    small = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    at = small.find(b"\xff\xc0")
    bomb = small[:at + 5] + struct.pack(">HH", 60000, 60000) + small[at + 9:]
    (log / "frames" / "000002.jpg").write_bytes(bomb)
    result = run(log, "--bundle", tiny_bundle, "--frames", "102")
    assert len(bomb) < 1000 and result.exit_code == EXIT_ERROR and "Traceback" not in result.output
    assert result.stderr.startswith(f"error: {log / 'log.json'}: frames[2].image: {log / 'frames' / '000002.jpg'}: "
                                    f"its header claims 60,000 x 60,000 pixels; expected at most 8,388,608 pixels "
                                    f"(16x the camera's 1024 x 512)")
    assert run(log, "--bundle", tiny_bundle, "--frames", "100", "--max-tokens", 2).exit_code == EXIT_OK  # not selected
