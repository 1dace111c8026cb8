"""Fleet fixtures: small recorder dumps of the tiny bundle, and how to compare result rows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.runtime.carla_agent import as_recorded
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.recorder import Recorder

MAX_TOKENS = 4
# Fields that say how long a frame took or where it ran: they differ between runs, nothing else may.
RUN_FIELDS = ("prefill_ms", "decode_ms_per_token", "worker")


def record_log(runner: DrivingRunner, directory: Path, frames: int, seed: int) -> Path:
    recorder = Recorder(max_frames=frames)
    for i in range(frames):
        frame = synthetic_frame(seed * 100 + i, width=224, height=112)
        speed, target_points = ego_state(seed * 100 + i)
        plan = runner.step(as_recorded(frame), float(speed[0]), target_points)
        recorder.record(frame, frame_id=10 * i, timestamp=i / 20, speed=float(speed[0]), target_points=target_points,
                        plan={"path": plan.path, "latency_ms": plan.latency_ms})
    return recorder.dump(directory)


@pytest.fixture(scope="session")
def fleet_logs(tiny_bundle, tmp_path_factory) -> list[Path]:
    """Three logs of 3, 2 and 3 frames; read-only (copy one to modify it)."""
    runner = DrivingRunner(tiny_bundle, warmup=0, threads=1)
    root = tmp_path_factory.mktemp("fleet-logs")
    return [record_log(runner, root / f"log{n}", frames, seed=n) for n, frames in enumerate((3, 2, 3))]


def read_rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def comparable(rows: list[dict]) -> dict[str, dict]:
    """Rows by key, without the fields that vary from run to run; a repeated key fails the test."""
    keyed = {}
    for row in rows:
        assert row["key"] not in keyed, f"duplicate row {row['key']}"
        keyed[row["key"]] = {k: v for k, v in row.items() if k not in RUN_FIELDS and k != "log"}
    return keyed


def assert_same_rows(found: list[dict], expected: list[dict]) -> None:
    found, expected = comparable(found), comparable(expected)
    assert sorted(found) == sorted(expected)
    for key in expected:
        assert found[key] == expected[key], key
    assert all(np.isfinite(r["replay_error_m"]) for r in expected.values() if r["status"] == "ok")
