"""The gate metrics and verdicts: pure functions of arrays, and the profile limits they read."""

from __future__ import annotations

import numpy as np
import pytest

from rtvla_edge.core.errors import ProfileError
from rtvla_edge.core.profiles import load_profile, profile_from_dict
from rtvla_edge.validate.gates import (GateCheck, divergence_margins, forced_agreement, format_gates,
                                       greedy_agreement, judge, token_cosine, waypoint_errors)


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


def test_forced_agreement_counts_only_positions_with_a_clear_margin():
    ref = np.zeros((1, 3, 5))
    ref[0, 0, [0, 1]] = [5.0, 1.0]  # clear: top-1 leads by 4
    ref[0, 1, [2, 3]] = [1.0, 0.99]  # a near-tie: any rounding may flip it
    ref[0, 2, [4, 0]] = [3.0, 0.0]  # clear
    cand = ref.copy()
    cand[0, 1, 3] = 2.0  # the near-tie flips: not counted
    cand[0, 2, 0] = 4.0  # a clear position flips: counted
    result = forced_agreement(ref, cand, clear_margin=0.5)
    assert result["counted"] == 2 and result["positions"] == 3
    assert result["agreement"] == pytest.approx(0.5)
    assert result["all_positions_agreement"] == pytest.approx(1 / 3)


def test_forced_agreement_with_nothing_clear_is_no_evidence_and_fails_its_gate():
    ref = np.zeros((1, 2, 4))
    result = forced_agreement(ref, ref, clear_margin=1.0)
    assert result["agreement"] is None and result["counted"] == 0
    check = GateCheck("decoder", "forced_agreement", result["agreement"], 0.5, "min")
    assert not check.passed and "could not be measured" in check.describe()


def test_waypoint_errors_are_point_distances_in_metres():
    ref = np.zeros((2, 3, 2))
    cand = ref.copy()
    cand[1, 2] = [3.0, 4.0]  # one point 5 m off
    errors = waypoint_errors(ref, cand)
    assert errors["max_m"] == pytest.approx(5.0)
    assert 0 < errors["p99_m"] < 5.0


def test_token_cosine():
    a = np.random.default_rng(0).standard_normal((1, 4, 8))
    assert token_cosine(a, 2 * a)["min"] == pytest.approx(1.0)
    assert token_cosine(a, -a)["min"] == pytest.approx(-1.0)


def test_a_failing_gate_names_graph_metric_and_margin():
    report = judge("int8", 4, {"driving": {"path_max_m": 0.3, "path_p99_m": 0.01}, "decoder": {"forced_agreement": 0.95}},
                   {"path_max_m": 0.25, "path_p99_m": 0.15, "forced_agreement": 0.9, "clear_margin": 0.1})
    assert not report.passed
    assert report.failures() == ["driving: path_max_m = 0.3, needs <= 0.25 (fails by 0.05)"]
    assert [c.metric for c in report.checks] == ["path_max_m", "path_p99_m", "forced_agreement"]  # settings skipped
    assert report.graph_gate("decoder")["passed"] is True
    assert "FAIL: driving: path_max_m" in format_gates(report)


def test_builtin_profiles_carry_gates_for_every_reduced_precision():
    for name in ("rtvla-tiny", "rtvla-small"):
        profile = load_profile(name)
        assert sorted(profile.gates) == ["fp16", "int4", "int8"]
        assert profile.gate_limits("int8")["path_max_m"] > 0


def test_profile_gate_errors_are_typed():
    base = {"model": _tiny_model()}
    with pytest.raises(ProfileError, match=r"\[gates.int8\] has unknown metrics \['path_error'\]"):
        profile_from_dict({**base, "gates": {"int8": {"path_error": 1.0}}}, "test", "t")
    with pytest.raises(ProfileError, match=r"\[gates.int3\] must be one of"):
        profile_from_dict({**base, "gates": {"int3": {}}}, "test", "t")
    with pytest.raises(ProfileError, match=r"no \[gates.int8\] limits"):
        profile_from_dict(base, "test", "t").gate_limits("int8")


def _tiny_model() -> dict:
    import tomllib
    from importlib import resources

    return tomllib.loads((resources.files("rtvla_edge") / "profiles" / "rtvla-tiny.toml").read_text())["model"]
