"""The demo's cost estimate and its refusals: what it says before a run, and when it will not start.

No demo runs here: the estimate is arithmetic over a reference run and a probe, and the refusal a
comparison with the free disk and memory handed in.
"""

from __future__ import annotations

import pytest

from rtvla_edge.core.errors import ResourceError, RtvlaError
from rtvla_edge.demo.costs import (
    GB,
    Phase,
    Probe,
    Reference,
    check_resources,
    estimate,
    format_estimate,
    probe_machine,
    render_costs,
)

REFERENCE = Reference(
    machine="Test CPU, 2 cores", stamp="2026-01-01T00:00:00Z", probe=Probe(python_mops=40.0, gemm_gflops=200.0),
    phases=(
        Phase("student init", 4.0, "gemm", "student checkpoint", "student"),
        Phase("student export", 30.0, "python", "student bundle", "student"),
        Phase("student validate", 10.0, "gemm", None, "student"),
        Phase("teacher init", 20.0, "gemm", "teacher checkpoint", "teacher"),
        Phase("teacher export", 100.0, "python", "teacher bundle", "teacher"),
    ),
    profile_s=60.0, peak_rss_cold_bytes=8 * GB, peak_rss_warm_bytes=5 * GB, teacher_parameters=1_000_000_000,
)
SIZES = {"student": 100_000_000, "teacher": 1_000_000_000}
COLD = {"student checkpoint", "student bundle", "teacher checkpoint", "teacher bundle"}


def test_cold_run_on_the_reference_machine_is_the_reference():
    plan = estimate(REFERENCE, REFERENCE.probe, COLD, SIZES, budget_s=300.0)
    assert plan.phases == {"student init": 4.0, "student export": 30.0, "student validate": 10.0,
                           "teacher init": 20.0, "teacher export": 100.0}
    assert plan.build_s == 120.0  # the lanes overlap: the longer one (the teacher's) sets the wall
    assert plan.profile_s == 60.0  # what profiling took there: it takes what it needs, not what is left
    assert plan.total_s == 180.0
    assert plan.disk_bytes == 4 * (2 * 100_000_000 + 2 * 1_000_000_000)  # checkpoint + bundle each, fp32
    assert plan.peak_rss_bytes == 8 * GB
    assert plan.notes == []


def test_reduced_precision_bundles_are_counted_at_their_own_bytes_per_parameter():
    reduced = {"student int8 bundle", "student int4 bundle"}
    plan = estimate(REFERENCE, REFERENCE.probe, COLD | reduced, SIZES, budget_s=300.0)
    fp32_only = estimate(REFERENCE, REFERENCE.probe, COLD, SIZES, budget_s=300.0)
    assert plan.disk_bytes - fp32_only.disk_bytes == pytest.approx((1.13 + 0.84) * 100_000_000)


def test_each_phase_scales_with_the_work_it_does():
    slow_python = Probe(python_mops=20.0, gemm_gflops=200.0)  # half the Python speed, same GEMM
    plan = estimate(REFERENCE, slow_python, COLD, SIZES, budget_s=300.0)
    assert plan.phases["teacher export"] == 200.0 and plan.phases["student export"] == 60.0
    assert plan.phases["teacher init"] == 20.0 and plan.phases["student validate"] == 10.0
    assert plan.build_s == 220.0
    slow_gemm = Probe(python_mops=40.0, gemm_gflops=100.0)
    plan = estimate(REFERENCE, slow_gemm, COLD, SIZES, budget_s=300.0)
    assert plan.phases["teacher init"] == 40.0 and plan.phases["teacher export"] == 100.0


def test_over_budget_says_so_and_profiling_scales_like_the_other_phases():
    plan = estimate(REFERENCE, Probe(python_mops=10.0, gemm_gflops=50.0), COLD, SIZES, budget_s=300.0)
    assert plan.build_s == 480.0  # teacher lane: 80 s init + 400 s export
    assert plan.profile_s == 240.0  # 60 s at a quarter of the GEMM speed
    assert plan.total_s == 720.0
    assert plan.notes == ["init/export/validate (480 s) and profiling (240 s) are expected to take 720 s: over the "
                          "300 s budget on this machine"]


def test_warm_run_builds_nothing_needs_no_disk_and_still_validates():
    plan = estimate(REFERENCE, REFERENCE.probe, set(), SIZES, budget_s=300.0)
    assert plan.phases == {"student validate": 10.0} and plan.build_s == 10.0 and plan.disk_bytes == 0
    assert plan.profile_s == 60.0 and plan.total_s == 70.0
    assert plan.peak_rss_bytes == 5 * GB


def test_only_missing_artefacts_are_estimated_and_counted():
    plan = estimate(REFERENCE, REFERENCE.probe, {"teacher bundle"}, SIZES, budget_s=300.0)
    assert plan.phases == {"student validate": 10.0, "teacher export": 100.0}
    assert plan.disk_bytes == 4 * 1_000_000_000
    assert plan.peak_rss_bytes == 8 * GB  # an export holds the teacher in torch and onnxruntime


def test_memory_scales_with_the_teacher():
    plan = estimate(REFERENCE, REFERENCE.probe, COLD, {"student": 1, "teacher": 2_000_000_000}, budget_s=300.0)
    assert plan.peak_rss_bytes == 16 * GB


def test_a_busier_machine_than_the_reference_is_reported_beside_the_estimate():
    busy = Probe(python_mops=40.0, gemm_gflops=200.0, others_cpu_share=0.5)
    plan = estimate(REFERENCE, busy, COLD, SIZES, budget_s=300.0)
    assert plan.notes == ["other processes use 50% of this machine's CPU now, 0% during the reference run: phases "
                          "take about 2.0x as long while that lasts (not included above)"]
    assert plan.total_s == 180.0  # the figures themselves stay the reference's, scaled by speed only


def test_a_load_like_the_reference_runs_is_not_a_note():
    same = Probe(python_mops=40.0, gemm_gflops=200.0, others_cpu_share=0.03)
    assert estimate(REFERENCE, same, COLD, SIZES, budget_s=300.0).notes == []


def test_refuses_without_enough_disk_and_names_both_figures(tmp_path):
    plan = estimate(REFERENCE, REFERENCE.probe, COLD, SIZES, budget_s=300.0)
    with pytest.raises(ResourceError) as caught:
        check_resources(plan, tmp_path / "cache", free_disk=3 * GB, available_memory=64 * GB)
    assert str(caught.value) == (
        f"demo: needs 8.8 GB of free disk under {tmp_path / 'cache'} for the checkpoints and bundles it has not "
        f"cached yet; found 3.0 GB free (set RTVLA_EDGE_CACHE to a roomier filesystem)")
    assert isinstance(caught.value, RtvlaError)  # the CLI prints it and exits 1


def test_refuses_without_enough_memory_and_names_both_figures(tmp_path):
    plan = estimate(REFERENCE, REFERENCE.probe, COLD, SIZES, budget_s=300.0)
    with pytest.raises(ResourceError) as caught:
        check_resources(plan, tmp_path, free_disk=100 * GB, available_memory=6 * GB)
    assert str(caught.value) == (
        "demo: needs about 8.0 GB of memory at its peak (measured on Test CPU, 2 cores); found 6.0 GB available "
        "(MemAvailable): close other programs or use a larger machine")


def test_accepts_a_machine_that_holds_the_run(tmp_path):
    plan = estimate(REFERENCE, REFERENCE.probe, COLD, SIZES, budget_s=300.0)
    check_resources(plan, tmp_path, free_disk=plan.disk_bytes, available_memory=plan.peak_rss_bytes)


def test_free_disk_is_read_from_the_nearest_existing_parent(tmp_path):
    plan = estimate(REFERENCE, REFERENCE.probe, set(), SIZES, budget_s=300.0)  # needs no disk
    check_resources(plan, tmp_path / "not" / "made" / "yet", available_memory=plan.peak_rss_bytes)


def test_plan_text_names_time_disk_memory_and_its_source():
    plan = estimate(REFERENCE, REFERENCE.probe, COLD, SIZES, budget_s=300.0)
    lines = format_estimate(plan).splitlines()
    assert lines[:4] == [
        "demo plan: about 180 s of a 300 s budget, 8.8 GB of disk, 8.0 GB of memory at the peak",
        "  student lane (beside the teacher's, on the other core): init ~4 s, export ~30 s, validate ~10 s",
        "  teacher lane: init ~20 s, export ~100 s",
        "  profile: ~60 s (each mode's runs stop once its median is known)",
    ]
    assert lines[4].startswith("  scaled from a cold run on Test CPU, 2 cores (2026-01-01T00:00:00Z)")


def test_plan_text_of_a_warm_run_says_nothing_is_built():
    lines = format_estimate(estimate(REFERENCE, REFERENCE.probe, set(), SIZES, budget_s=300.0)).splitlines()
    assert lines[1:3] == ["  student lane (beside the teacher's, on the other core): validate ~10 s",
                          "  teacher lane: cached, nothing to build"]


def test_probe_measures_positive_speeds():
    probe = probe_machine(python_loops=20_000, gemm_n=64, seconds=0.01)
    assert probe.python_mops > 0 and probe.gemm_gflops > 0


def test_cost_lines_compare_actual_with_the_plan():
    plan = estimate(REFERENCE, REFERENCE.probe, COLD, SIZES, budget_s=300.0)
    demo = {"plan": plan.to_json(), "actual": {
        "wall_s": 290.4, "disk_bytes": 8.7 * GB, "peak_rss_teacher_lane_bytes": 7 * GB,
        "peak_rss_student_lane_bytes": 2 * GB, "machine_load": {"others_cpu_share": 0.125}}}
    assert render_costs(demo) == [
        "  cost: wall 290 s (estimated 180.0 s); disk written 8.7 GB (estimated 8.8 GB); peak RSS 7.0 GB "
        "(teacher lane and profiling) + 2.0 GB (student lane) <= 9.0 GB (estimated 8.0 GB)",
        "  other processes' CPU share during the run: 12%",
    ]
