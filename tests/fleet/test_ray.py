"""The Ray engine on a local 2-CPU Ray: the local engine's rows, through a killed actor and an interrupt.

One Ray start for the whole test session (it takes seconds on 2 cores); few, small runs.
"""

from __future__ import annotations

import shutil
import time

import numpy as np

import pytest

from rtvla_edge.fleet import EngineOptions, explain_logs
from rtvla_edge.fleet.explainer import FrameExplainer
from tests.fleet.conftest import MAX_TOKENS, assert_same_rows, read_rows

ray = pytest.importorskip("ray", reason='Ray is the optional "fleet" extra: pip install "rtvla-edge[fleet]"')
pytest.importorskip("ray.data", reason="Ray Data (ray[data]) is not installed")

RAY = EngineOptions(engine="ray", workers=2, threads=1, batch_size=2)


@pytest.fixture(scope="session")
def local_ray():
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_rows(fleet_logs, tiny_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "results.jsonl"
    explain_logs(fleet_logs, tiny_bundle, out, engine=EngineOptions(threads=1, batch_size=2),
                 max_new_tokens=MAX_TOKENS)
    return read_rows(out)


def test_ray_rows_equal_the_local_engines_row_for_row(local_ray, local_rows, fleet_logs, tiny_bundle, tmp_path):
    out = tmp_path / "results.jsonl"
    summary = explain_logs(fleet_logs, tiny_bundle, out, engine=RAY, max_new_tokens=MAX_TOKENS)
    assert (summary.done, summary.skipped, summary.failed) == (8, 0, 0)
    rows = read_rows(out)
    assert_same_rows(rows, local_rows)
    assert len({r["worker"] for r in rows}) == 2  # both actors did work


def test_a_pool_larger_than_the_cluster_is_refused_before_it_waits(local_ray, fleet_logs, tiny_bundle, tmp_path):
    from rtvla_edge.core.errors import FleetError

    with pytest.raises(FleetError, match=r"--workers 3 x --threads-per-worker 1 = 3 CPUs, but the Ray cluster has 2"):
        explain_logs(fleet_logs, tiny_bundle, tmp_path / "r.jsonl", engine=EngineOptions(engine="ray", workers=3))


def test_a_killed_actor_is_replaced_and_its_batch_retried(local_ray, local_rows, fleet_logs, tiny_bundle, tmp_path):
    marker = tmp_path / "killed"

    class DiesOnce(FrameExplainer):
        """Kills its own actor (ray.kill, restart allowed) in the middle of its first batch, once per test."""

        def __call__(self, batch):
            if not marker.exists():
                marker.write_text(self.worker)
                ray.kill(ray.get_runtime_context().current_actor, no_restart=False)
                time.sleep(60)  # the kill lands before this returns
            return super().__call__(batch)

    out = tmp_path / "results.jsonl"
    summary = explain_logs(fleet_logs, tiny_bundle, out, engine=RAY, max_new_tokens=MAX_TOKENS, worker=DiesOnce)
    assert marker.exists()
    assert (summary.done, summary.failed) == (8, 0)
    assert_same_rows(read_rows(out), local_rows)  # nothing lost, nothing twice


def test_a_rerun_after_an_interrupted_ray_run_does_only_the_rest(local_ray, local_rows, fleet_logs, tiny_bundle,
                                                                tmp_path):
    out = tmp_path / "results.jsonl"

    def stop(rows):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        explain_logs(fleet_logs, tiny_bundle, out, engine=RAY, max_new_tokens=MAX_TOKENS, on_rows=stop)
    first = len(read_rows(out))
    assert 0 < first < 8
    shutil.copy(out, tmp_path / "after-interrupt.jsonl")
    rest = explain_logs(fleet_logs, tiny_bundle, out, engine=RAY, max_new_tokens=MAX_TOKENS)
    assert (rest.done, rest.skipped) == (8 - first, first)
    assert_same_rows(read_rows(out), local_rows)


def test_teacher_targets_on_ray_equal_the_local_engines(local_ray, tmp_path):
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.distill.data import SyntheticData, write_folder
    from rtvla_edge.distill.targets import KEYS, TeacherTargets
    from rtvla_edge.fleet.teacher_targets import teacher_targets
    from rtvla_edge.models.checkpoint import init_checkpoint

    data = write_folder(tmp_path / "data", SyntheticData(6, load_profile("rtvla-tiny").config,
                                                        load_profile("simlingo-tiny").config), source="test")
    init_checkpoint("simlingo-tiny", tmp_path / "teacher.pt", seed=1)
    made = {}
    for name, engine in (("local", EngineOptions(threads=1, batch_size=2)), ("ray", RAY)):
        summary = teacher_targets(tmp_path / "teacher.pt", data, tmp_path / name, "rtvla-tiny", engine=engine, top_k=16)
        assert summary.samples == 6
        made[name] = TeacherTargets(tmp_path / name)
    for i in range(6):
        local, remote = made["local"][i], made["ray"][i]
        for key in KEYS:
            assert np.array_equal(local[key], remote[key]), (i, key)


def test_a_signed_bundle_runs_on_ray_actors_that_are_handed_the_keys(local_ray, fleet_logs, signed_bundle, keys,
                                                                     tmp_path):
    """The driver checks the signature and hands each actor the keys as raw bytes (no key file is
    needed on a node); each actor checks the signature again before it runs a frame."""
    pytest.importorskip("cryptography", reason="signed bundles need the `sign` extra (in the test extra)")
    from rtvla_edge.runtime.signature import raw_public_keys

    seen = tmp_path / "seen"
    seen.mkdir()

    class RecordsItsKeys(FrameExplainer):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            signed_by = self.runner.bundle.signed_by
            (seen / self.worker.replace(":", "-")).write_bytes(signed_by.encode() + b"".join(kwargs["trusted_keys"]))

    out = tmp_path / "results.jsonl"
    summary = explain_logs(fleet_logs[:1], signed_bundle, out, engine=RAY, max_new_tokens=MAX_TOKENS,
                           worker=RecordsItsKeys, trusted_keys=[keys[1]])
    assert (summary.done, summary.failed) == (3, 0)
    records = [p.read_bytes() for p in seen.iterdir()]
    assert records and all(r == keys[2].encode() + b"".join(raw_public_keys(keys[1])) for r in records)
