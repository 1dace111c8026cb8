"""The gate metrics and verdicts: pure functions of arrays, and the profile limits they read."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtvla_edge.core.errors import ProfileError
from rtvla_edge.core.profiles import load_profile, profile_from_dict
from rtvla_edge.validate.gates import (CANNOT_JUDGE, GateCheck, GateReport, NextTokenFigures, divergence_margins,
                                       format_gates, greedy_agreement, judge, token_cosine, waypoint_errors)


def test_greedy_agreement_is_the_matching_prefix_not_the_matching_count():
    ref = np.array([[1, 2, 3, 4], [1, 2, 3, 4]])
    # sample 0 flips at step 1 then happens to agree again: only the prefix (1 of 4) counts
    cand = np.array([[1, 9, 3, 4], [1, 2, 3, 4]])
    assert greedy_agreement(ref, cand) == pytest.approx((1 / 4 + 4 / 4) / 2)
    assert greedy_agreement(ref, ref) == 1.0
    assert greedy_agreement(ref, np.zeros_like(ref)) == 0.0


def test_divergence_margins_are_the_reference_margins_where_greedy_first_differs():
    ref_tokens = np.array([[1, 2, 3], [1, 2, 3], [1, 2, 3]])
    ref_logits = np.zeros((3, 3, 5))
    ref_logits[0, 1, [2, 4]] = [1.0, 0.9]  # sample 0 first differs at step 1: a near tie (margin 0.1)
    ref_logits[0, 2, [3, 0]] = [9.0, 0.0]  # a later, clear step is not the first divergence
    ref_logits[2, 0, [1, 0]] = [4.0, 1.5]  # sample 2 differs at step 0 with margin 2.5
    found = np.array([[1, 4, 0], [1, 2, 3], [0, 2, 3]])  # sample 1 agrees throughout: no entry
    assert divergence_margins(ref_tokens, ref_logits, found) == [pytest.approx(0.1), pytest.approx(2.5)]
    assert divergence_margins(ref_tokens, ref_logits, ref_tokens) == []


def test_next_token_figures_are_the_fields_ppl_ratio_kl_and_same_top1():
    # Position 0: fp32 says 60/40 for ids 0/1, the candidate 30/70; the text's next id is 1.
    # Position 1: both put all their mass on id 2 (to within 1e-30); the text's next id is 2.
    p = np.log(np.array([[0.6, 0.4, 1e-30], [1e-30, 1e-30, 1.0]]))
    q = np.log(np.array([[0.3, 0.7, 1e-30], [1e-30, 1e-30, 1.0]]))
    stats = NextTokenFigures()
    stats.add(p[:1], q[:1], np.array([1]))
    stats.add(p[1:], q[1:], np.array([2]))  # rows may come in several calls
    figures = stats.figures()
    kl0 = 0.6 * math.log(0.6 / 0.3) + 0.4 * math.log(0.4 / 0.7)
    assert figures["kl_mean"] == pytest.approx(kl0 / 2, rel=1e-9)
    assert figures["kl_p99"] == pytest.approx(float(np.percentile([kl0, 0.0], 99)), rel=1e-9)
    # NLL of the text: fp32 -ln 0.4 + 0, candidate -ln 0.7 + 0: ppl ratio exp((ln 0.4 - ln 0.7) / 2)
    assert figures["ppl_ratio"] == pytest.approx(math.sqrt(0.4 / 0.7), rel=1e-9)
    assert figures["same_top1"] == pytest.approx(0.5)  # position 0: fp32 picks id 0, the candidate id 1
    assert figures["positions"] == 2 and figures["reference_ppl"] == pytest.approx(math.sqrt(1 / 0.4), rel=1e-9)
    same = NextTokenFigures()
    same.add(p, p, np.array([1, 2]))
    assert same.figures()["kl_mean"] == 0.0 and same.figures()["ppl_ratio"] == 1.0


def test_waypoint_errors_are_point_distances_in_metres_and_relative_to_the_plans_extent():
    ref = np.zeros((2, 3, 2))
    ref[0, :, 0] = [2.0, 5.0, 10.0]  # a 10 m plan
    ref[1, :, 0] = [0.1, 0.2, 0.3]  # a 0.3 m plan: judged against the 1 m floor
    cand = ref.copy()
    cand[0, 2] += [0.0, 0.5]  # 0.5 m off at the far end of 10 m: 5%
    cand[1, 1] += [0.3, 0.4]  # 0.5 m off on a stopped car's plan: 50% of the 1 m floor
    errors = waypoint_errors(ref, cand)
    assert errors["max_m"] == pytest.approx(0.5) and errors["extent_m"] == pytest.approx(10.0)
    assert errors["max_rel"] == pytest.approx(0.5)
    only_far = waypoint_errors(ref[:1], cand[:1])
    assert only_far["max_rel"] == pytest.approx(0.05) and 0 < only_far["p99_rel"] < 0.05


def test_token_cosine():
    a = np.random.default_rng(0).standard_normal((1, 4, 8))
    assert token_cosine(a, 2 * a)["min"] == pytest.approx(1.0)
    assert token_cosine(a, -a)["min"] == pytest.approx(-1.0)


def test_a_failing_gate_names_graph_metric_and_margin():
    report = judge("int8", 4, {"driving": {"path_max_m": 0.3, "path_p99_m": 0.01}, "decoder": {"kl_mean": 0.001}},
                   {"path_max_m": 0.25, "path_p99_m": 0.15, "kl_mean": 0.002})
    assert report.failed and report.passed is False
    assert report.failures() == ["driving: path_max_m = 0.3, needs <= 0.25 (fails by 0.05)"]
    assert [c.metric for c in report.checks] == ["path_max_m", "path_p99_m", "kl_mean"]
    assert report.graph_gate("decoder")["passed"] is True
    assert "FAIL: driving: path_max_m" in format_gates(report)


def test_a_model_that_cannot_be_judged_gets_no_pass_and_no_failure():
    report = judge("int4", 2, {"driving": {"path_max_m": 0.1}, "decoder": {"kl_mean": 0.9}},
                   {"path_max_m": 0.25, "kl_mean": 0.05}, judgeable=lambda graph, metric: graph != "decoder")
    decoder = next(c for c in report.checks if c.graph == "decoder")
    assert decoder.passed is None and decoder.to_json()["passed"] is None and decoder.value == 0.9
    assert "cannot judge" in decoder.describe()
    assert report.passed is None and not report.failed and report.failures() == []
    assert report.graph_passed("driving") is True and report.graph_passed("decoder") is None
    assert format_gates(report).splitlines()[-1].startswith("NOT JUDGED")
    assert CANNOT_JUDGE == "untrained weights: the language gate cannot judge this model"


def test_a_figure_that_could_not_be_measured_fails_its_check():
    check = GateCheck("decoder", "kl_mean", None, 0.05, "max", judged_on="SmolLM2-135M as imported")
    assert check.passed is False and "could not be measured" in check.describe()
    assert GateReport("int4", 1, [check]).failed
    assert GateCheck("decoder", "kl_mean", None, 0.05, "max", judgeable=False).passed is None


def test_an_fp32_graph_without_checks_is_proven_only_when_said_so():
    report = GateReport("int8+fp32", 1, [], proven={"resampler": "fp32: proven by parity"})
    assert report.graph_passed("resampler") is True and report.graph_passed("decoder") is None
    assert report.graph_gate("resampler")["proven"] == "fp32: proven by parity"


def test_every_student_profile_carries_the_student_gates_with_its_own_overrides():
    for name in ("rtvla-tiny", "rtvla-small", "rtvla-smollm2"):
        profile = load_profile(name)
        assert sorted(profile.gates) == ["fp16", "int4", "int8"]
        assert profile.gate_limits("int8")["kl_mean"] == 0.002 and profile.gate_limits("int4")["same_top1"] == 0.9
        assert profile.gate_limits("int8")["path_max_rel"] == 0.05
    custom = profile_from_dict({"model": _tiny_model(), "gates": {"int8": {"path_max_m": 0.1}}}, "test", "t")
    assert custom.gate_limits("int8")["path_max_m"] == 0.1 and custom.gate_limits("int8")["kl_mean"] == 0.002
    assert load_profile("simlingo-tiny").gates == {}  # a teacher ships at fp32


def test_profile_gate_errors_are_typed():
    base = {"model": _tiny_model()}
    with pytest.raises(ProfileError, match=r"\[gates.int8\] has unknown metrics \['forced_agreement'\]"):
        profile_from_dict({**base, "gates": {"int8": {"forced_agreement": 0.9}}}, "test", "t")
    with pytest.raises(ProfileError, match=r"\[gates.int3\] must be one of"):
        profile_from_dict({**base, "gates": {"int3": {}}}, "test", "t")
    with pytest.raises(ProfileError, match=r"\[gates.int8\] limits must be numbers, found \{'kl_mean': '0.1'\}"):
        profile_from_dict({**base, "gates": {"int8": {"kl_mean": "0.1"}}}, "test", "t")
    with pytest.raises(ProfileError, match=r"no \[gates.fp16\] limits"):
        load_profile("simlingo-tiny").gate_limits("fp16")


def _tiny_model() -> dict:
    import tomllib
    from importlib import resources

    return tomllib.loads((resources.files("rtvla_edge") / "profiles" / "rtvla-tiny.toml").read_text())["model"]
