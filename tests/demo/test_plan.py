"""`rtvla-edge demo`'s plan: what it finds cached, and its refusal before anything is written."""

from __future__ import annotations

from click.testing import CliRunner

from rtvla_edge.cli import main
from rtvla_edge.demo import costs
from rtvla_edge.demo.pipeline import STUDENTS, TEACHER, missing_artefacts
from rtvla_edge.demo.plan import plan_demo
from rtvla_edge.demo.reference import EPYC_AVX2, EPYC_AVX512, XEON_AMX
from rtvla_edge.exporters.cache import artefact_dir
from rtvla_edge.runtime import cpu

REDUCED = {"student int8 bundle", "student int4 bundle"}
ALL = {"student checkpoint", "student bundle", "teacher checkpoint", "teacher bundle"} | REDUCED
AMX_XEON_FLAGS = {"avx2", "avx512f", "avx512_vnni", "amx_int8", "amx_bf16"}


def test_missing_artefacts_follow_the_cache(tmp_path):
    assert missing_artefacts(tmp_path) == ALL
    student = artefact_dir(STUDENTS[0].profile, STUDENTS[0].seed, tmp_path)
    student.mkdir(parents=True)
    (student / "ckpt.pt").write_bytes(b"")
    assert missing_artefacts(tmp_path) == ALL - {"student checkpoint"}
    (student / "bundle").mkdir()  # a bundle directory without its manifest is no bundle
    assert missing_artefacts(tmp_path) == ALL - {"student checkpoint"}
    (student / "bundle" / "manifest.json").write_text("{}")
    teacher = artefact_dir(TEACHER.profile, TEACHER.seed, tmp_path)
    teacher.mkdir(parents=True)
    (teacher / "ckpt.pt").write_bytes(b"")
    assert missing_artefacts(tmp_path) == {"teacher bundle"} | REDUCED
    (student / "bundle-int8").mkdir()
    (student / "bundle-int8" / "manifest.json").write_text("{}")
    assert missing_artefacts(tmp_path) == {"teacher bundle", "student int4 bundle"}


def test_demo_refuses_a_full_disk_before_writing_anything(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("RTVLA_EDGE_CACHE", str(cache))
    monkeypatch.setattr(costs, "free_disk_bytes", lambda path: 1e9)
    result = CliRunner().invoke(main, ["demo"])
    assert result.exit_code == 1, result.output
    assert "error: demo: needs 8.9 GB of free disk under " in result.output
    assert "found 1.0 GB free (set RTVLA_EDGE_CACHE to a roomier filesystem)" in result.output
    assert not cache.exists()


def test_demo_refuses_too_little_memory(tmp_path, monkeypatch):
    monkeypatch.setenv("RTVLA_EDGE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(costs, "available_memory_bytes", lambda: 2e9)
    monkeypatch.setattr(cpu, "cpu_flags", lambda: frozenset(AMX_XEON_FLAGS))
    result = CliRunner().invoke(main, ["demo", "--plan"])
    assert result.exit_code == 1, result.output
    assert "GB of memory at its peak (measured on Intel Xeon" in result.output
    assert "found 2.0 GB available (MemAvailable)" in result.output


def test_demo_plan_prints_the_cost_and_stops(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("RTVLA_EDGE_CACHE", str(cache))
    monkeypatch.setattr(costs, "free_disk_bytes", lambda path: 1e12)
    monkeypatch.setattr(costs, "available_memory_bytes", lambda: 1e12)
    result = CliRunner().invoke(main, ["demo", "--plan"])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("demo plan: about ")
    assert "8.9 GB of disk" in result.output and "teacher lane: init ~" in result.output
    assert not cache.exists()


def test_the_plan_scales_the_cold_run_of_a_cpu_with_the_same_int8_recipe(tmp_path, monkeypatch):
    """Each CPU kind's plan starts from a measured cold run of that kind: an AVX2-only CPU derives int8
    with 7-bit weights and a search for the nodes to keep fp32, which an AMX or VNNI CPU does not run;
    a VNNI CPU without AMX has its own run because the probe misreads its speed against the Xeon's."""
    monkeypatch.setenv("RTVLA_EDGE_CACHE", str(tmp_path / "cache"))
    for flags, reference in ((AMX_XEON_FLAGS, XEON_AMX), ({"avx2", "avx512f", "avx512_vnni"}, EPYC_AVX512),
                             ({"avx2"}, EPYC_AVX2), (set(), EPYC_AVX2)):
        monkeypatch.setattr(cpu, "cpu_flags", lambda flags=flags: frozenset(flags))
        plan = plan_demo(300.0, check=False)
        assert plan.reference is reference, flags
        assert set(plan.phases) == {p.name for p in reference.phases}  # a cold cache: every phase runs
