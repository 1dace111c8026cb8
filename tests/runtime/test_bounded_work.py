"""Work on the control and language paths is bounded by what the input can mean: decoding by what the
decoder holds, token ids by the vocabulary, the controller by the distance a plan can span, and the
driving runner flags outputs that are not a plan."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rtvla_edge.core.errors import InputError
from rtvla_edge.runtime.controller import WaypointController, resample_path
from rtvla_edge.runtime.driving import DrivingRunner, check_waypoints
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.session import SessionConfig


@pytest.fixture(scope="module")
def language(tiny_bundle):
    return LanguageRunner(tiny_bundle, SessionConfig(threads=1))  # a path, as DrivingRunner takes


@pytest.fixture(scope="module")
def visual(language):
    return np.random.default_rng(3).normal(size=(1, *language.visual_shape)).astype(np.float32)


# --- decoding ----------------------------------------------------------------------------------------
def test_max_new_tokens_beyond_what_the_decoder_holds_is_refused_before_any_work(language, visual):
    room = language.max_positions - language.num_latents - len(language.prompt_ids)
    with pytest.raises(InputError, match=rf"max_new_tokens: expected at most {room} \(the bundle's decoder holds "
                                         rf"language.max_positions = 4096 positions, {4096 - room} of them taken "
                                         r"before the commentary\), found 1000000000"):
        language.generate(visual, max_new_tokens=10**9)
    assert language.kv._ones.size < 10**6  # nothing was reserved for the refused generation
    assert language.generate(visual, max_new_tokens=2, stop_ids=()).tokens.shape == (1, 2)


def test_explain_refuses_too_many_tokens_before_replaying_a_frame(tiny_bundle, tmp_path):
    from click.testing import CliRunner

    from rtvla_edge.cli import main
    from rtvla_edge.runtime.recorder import Recorder

    recorder = Recorder(max_frames=2, fps=20.0)
    recorder.record(np.zeros((512, 1024, 3), np.uint8), frame_id=0, timestamp=0.0, speed=1.0,
                    target_points=np.array([[10.0, 0.0], [20.0, 0.0]]), plan={})
    log = recorder.dump(tmp_path / "log")
    result = CliRunner().invoke(main, ["explain", str(log), "--bundle", str(tiny_bundle), "--max-tokens", "100000"])
    assert result.exit_code == 1
    assert "error: max_new_tokens: expected at most" in result.output and "Traceback" not in result.output


@pytest.mark.parametrize("ids, found", [
    (np.array([[-1]]), r"\[-1\]"),
    (np.array([[151655]]), r"\[151655\]"),
    (np.array([[5, 2**40]]), r"\[1099511627776\]"),
])
def test_token_ids_outside_the_vocabulary_are_input_errors(language, visual, ids, found):
    latents = language.latents(visual)
    with pytest.raises(InputError, match=rf"token_ids: expected token ids in \[0, 151655\), the decoder's "
                                         rf"vocabulary, found {found}"):
        language.logits_without_cache(latents, ids)
    with pytest.raises(InputError, match=rf"input_ids: expected token ids in \[0, 151655\).*found {found}"):
        language.kv.step(ids, language.kv.no_embeds(1), language.kv.empty_cache(1))


def test_float_token_ids_are_refused(language, visual):
    with pytest.raises(InputError, match="expected an integer array of token ids, found float64"):
        language.logits_without_cache(language.latents(visual), np.array([[1.0]]))


# --- the controller -----------------------------------------------------------------------------------
def straight(length_m: float, points: int = 20) -> np.ndarray:
    return np.stack([np.linspace(length_m / points, length_m, points), np.zeros(points)], axis=1)


SPEED_WAYPOINTS = np.stack([np.arange(1, 11) * 1.0, np.zeros(10)], axis=1)


@pytest.mark.parametrize("length", [1e6, 1e9, 1e300])
def test_an_absurd_path_is_refused_without_resampling_it(length):
    controller = WaypointController()
    start = time.perf_counter()
    with pytest.raises(InputError, match=r"path: expected points within 1000 m of the ego vehicle, found \["):
        controller.step(straight(length), SPEED_WAYPOINTS, 5.0)
    assert time.perf_counter() - start < 5.0  # sanity only: the reported 1e9 m case was a 74.5 GB allocation


def test_resampling_stops_at_the_farthest_aim_point_and_steers_the_same():
    path = straight(900.0)
    bounded, full = resample_path(path, 0.1, max_samples=106), resample_path(path, 0.1)
    assert (len(bounded), len(full)) == (106, 8999)
    np.testing.assert_array_equal(bounded, full[:106])  # every sample the controller can aim at
    # The steer depends on the first 10.6 m only: a 900 m path steers as its first 20 m do.
    bend = np.concatenate([straight(20.0) + [[0.0, 0.0]], straight(880.0) + [[20.0, 4.0]]])
    long, short = WaypointController(), WaypointController()
    for speed in (2.0, 8.0, 20.0):
        assert long.step(bend, SPEED_WAYPOINTS, speed) == short.step(bend[:20], SPEED_WAYPOINTS, speed)


def test_speed_waypoints_far_away_are_refused():
    with pytest.raises(InputError, match="speed_waypoints: expected points within 1000 m"):
        WaypointController().step(straight(20.0), SPEED_WAYPOINTS * 1e4, 5.0)


# --- the driving runner's own outputs -----------------------------------------------------------------
def test_check_waypoints_names_non_finite_and_absurd_outputs():
    good = straight(20.0).astype(np.float32)
    assert check_waypoints(good, good[:10]) is None
    nan = good.copy()
    nan[3, 1] = np.nan
    assert check_waypoints(nan, good[:10]) == "path: the graph produced non-finite values (1 of 40)"
    far = good[:10] * 1e5
    assert check_waypoints(good, far) == ("speed_waypoints: the graph produced a point 1e+06 m from the ego "
                                          "vehicle, beyond the 1000 m any plan lies within")


def test_a_plan_says_whether_its_outputs_are_sound(tiny_bundle):
    runner = DrivingRunner(tiny_bundle, threads=1, warmup=0)
    frame = np.zeros((512, 1024, 3), np.uint8)
    plan = runner.step(frame, 3.0, [[10.0, 0.0], [20.0, 0.0]])
    assert plan.ok and plan.output_error is None
    lane = runner._lane()
    run = runner.session.run_with_iobinding

    def broken(binding):  # a graph whose arithmetic overflowed
        run(binding)
        lane.outputs["path"][0, 5] = np.inf

    runner.session = type("Session", (), {"run_with_iobinding": staticmethod(broken)})()
    plan = runner.step(frame, 3.0, [[10.0, 0.0], [20.0, 0.0]])
    assert not plan.ok and plan.output_error.startswith("path: the graph produced non-finite values")
