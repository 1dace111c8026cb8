"""The CARLA agent soak: random valid and invalid ticks mixed, in CARLA's sensor format. Zero
exceptions out of `run_step`, every invalid tick braked and logged with its reason, RSS bounded.

1,000 ticks run in the default suite (about 10 ms a tick on a 2-core CPU: the JPEG round trip of a
1024x512 frame, the tiny bundle, the controller, the recorder); the 10,000-tick soak of the issue
runs with RTVLA_LONG_SOAK=1 (about 2 minutes), e.g.

    RTVLA_LONG_SOAK=1 pytest -q tests/runtime/test_carla_soak.py
"""

from __future__ import annotations

import json
import logging
import math
import os

import numpy as np
import psutil
import pytest

from rtvla_edge.runtime.carla_agent import BRAKE_FRAMES, RTVLAAgent
from tests.runtime.test_carla_agent import location_to_gps, north_route, sensor_data

# RSS may grow while allocators and onnxruntime's arenas settle; a leak of even 10 kB a tick would
# pass this bound only below 3,200 ticks, and the reported baseline is 0.6 MB over 5,000 steps.
RSS_GROWTH_LIMIT_MB = 32.0
WARM_TICKS = 100  # RSS is measured from here: the first ticks allocate buffers once


def corrupt(data: dict, kind: str, rng: np.random.Generator) -> dict:
    """One of the invalid readings a simulator or a broken bridge can deliver."""
    if kind == "missing sensor":
        del data[str(rng.choice(sorted(data)))]
    elif kind == "nan speed":
        data["speed"] = (0, {"speed": float("nan")})
    elif kind == "absurd speed":
        data["speed"] = (0, {"speed": float(rng.choice([-5.0, 400.0, 1e9]))})
    elif kind == "empty frame":
        data["rgb_front"] = (0, np.zeros((0, 0, 4), np.uint8))
    elif kind == "wrong-size frame":
        data["rgb_front"] = (0, np.zeros((256, 512, 4), np.uint8))
    elif kind == "float frame":
        data["rgb_front"] = (0, np.zeros((512, 1024, 4), np.float32))
    elif kind == "nan gnss":
        data["gps"] = (0, np.array([math.nan, 0.0, 0.0]))
    elif kind == "short imu":
        data["imu"] = (0, np.zeros(3))
    elif kind == "not a pair":
        data["speed"] = {"speed": 3.0}
    elif kind == "not a dict":
        return [data]  # type: ignore[return-value]
    return data


INVALID = ("missing sensor", "nan speed", "absurd speed", "empty frame", "wrong-size frame", "float frame",
           "nan gnss", "short imu", "not a pair", "not a dict")


class Counter(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.count = 0

    def emit(self, record):
        self.count += 1


def soak(agent: RTVLAAgent, ticks: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    counter = Counter()
    logger = logging.getLogger("rtvla_edge.runtime.carla_agent")
    logger.addHandler(counter)
    process = psutil.Process()
    invalid_ticks, rolled_back, warm_rss = [], 0, None
    try:
        for i in range(ticks):
            if i == WARM_TICKS:
                warm_rss = process.memory_info().rss
            # Valid ticks drive north along the route at 10 m/s, now and then rolling back slightly.
            speed = -0.05 if rng.random() < 0.05 else 10.0
            rolled_back += speed < 0
            data = sensor_data(i, position=(0.0, -0.5 * i), speed=speed)
            if i >= BRAKE_FRAMES and rng.random() < 0.3:
                data = corrupt(data, INVALID[int(rng.integers(len(INVALID)))], rng)
                invalid_ticks.append(i)
            faults_before = agent.tick_stats().faults
            control = agent.run_step(data, timestamp=i / 20.0)  # an exception here fails the test
            braked = (control.throttle, control.brake) == (0.0, 1.0)
            if invalid_ticks and invalid_ticks[-1] == i:
                assert braked and agent.faults[-1].frame_id == i, f"tick {i}: invalid but not braked and logged"
            else:
                assert agent.tick_stats().faults == faults_before, f"tick {i}: {agent.faults[-1].reason}"
    finally:
        logger.removeHandler(counter)
    return {"ticks": ticks, "invalid": invalid_ticks, "rolled_back": rolled_back, "logged": counter.count,
            "rss_growth_mb": (process.memory_info().rss - warm_rss) / 2**20}


@pytest.fixture
def agent(tiny_bundle, tmp_path):
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps({"bundle": str(tiny_bundle), "record_frames": 20, "deadline_ms": 1000.0,
                                "threads": 1}))
    agent = RTVLAAgent()
    agent.setup(str(conf))
    route = [location_to_gps(*point) for point in north_route(count=2100)]  # 10.5 km, 5 m apart
    agent.set_global_plan([({"lat": lat, "lon": lon, "z": 0.0}, 4) for lat, lon in route], [(None, 4)] * len(route))
    return agent


def check(agent: RTVLAAgent, result: dict) -> None:
    invalid = result["invalid"]
    assert len(invalid) > 0.2 * result["ticks"] and result["rolled_back"] > 0
    stats = agent.tick_stats()
    assert stats.ticks == result["ticks"]
    assert stats.faults == len(invalid) == result["logged"]  # every invalid tick, and nothing else
    kept = list(agent.faults)
    assert [f.frame_id for f in kept] == invalid[-len(kept):]
    assert len(agent.recorder) == 20  # bounded
    assert result["rss_growth_mb"] < RSS_GROWTH_LIMIT_MB, result["rss_growth_mb"]


def test_soak_1000_mixed_ticks(agent):
    check(agent, soak(agent, 1000))


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("RTVLA_LONG_SOAK") != "1",
                    reason="the 10,000-tick soak takes ~2 min; run it with RTVLA_LONG_SOAK=1")
def test_soak_10000_mixed_ticks(agent):
    result = soak(agent, 10_000, seed=1)
    print(f"\nsoak: {result['ticks']} ticks, {len(result['invalid'])} invalid (all braked and logged), "
          f"{result['rolled_back']} rolling back, RSS growth {result['rss_growth_mb']:.1f} MB after "
          f"{WARM_TICKS} warm-up ticks")
    check(agent, result)
