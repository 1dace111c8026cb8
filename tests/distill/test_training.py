"""Short runs on the tiny pair: each stage lowers what it distils; resumption; the result exports.

The thresholds are measured ratios with margin (torch 2.13 CPU, one thread, these seeds):
stage 1, 30 steps: student-teacher waypoint L1 4.7x lower (distillation terms only) and the
ground-truth error 2.9x lower (all terms); stage 2, 20 steps: L_kl 2.2x and L_lgt 2.5x lower;
on-policy, 30 steps: KL on fresh rollouts 0.73 of its initial value on an Intel Xeon (AVX-512); the
rollouts are greedy, so the last bits of each CPU's kernels change which tokens are sampled, and at
15 steps the same run gave 0.64 on an AMD EPYC but 0.82 on the Xeon.
"""

from __future__ import annotations

import pytest
import torch

from rtvla_edge.distill.data import collate
from rtvla_edge.distill.features import teacher_driving_features
from rtvla_edge.distill.losses import LossWeights
from rtvla_edge.distill.schedule import TrainOptions
from rtvla_edge.distill.state import load_state, state_path
from rtvla_edge.distill.steps import STEP_LOSSES
from rtvla_edge.distill.trainer import distill
from rtvla_edge.models.checkpoint import load_checkpoint
from tests.distill.conftest import make_student, make_teacher

NO_CHECKPOINTS = 10 ** 6  # still one at the end of each stage


def waypoint_error(student, teacher, batch, against_teacher: bool) -> float:
    """Mean L1 (m) of the student's path and speed waypoints against the teacher's or the ground truth."""
    with torch.no_grad():
        out = student(batch["image"], batch["speed"], batch["target_points"])
        if against_teacher:
            target = teacher_driving_features(teacher, batch["teacher_image"], batch["speed"], batch["target_points"])
            path, speed = target.path, target.speed_waypoints
        else:
            path, speed = batch["path"], batch["speed_waypoints"]
    return float((out["path"] - path).abs().mean() + (out["speed_waypoints"] - speed).abs().mean())


def eval_terms(stage, student, teacher, batch, options) -> dict[str, float]:
    with torch.no_grad():
        _, terms = STEP_LOSSES[stage](student, teacher, None, batch, options)
    return {k: float(v) for k, v in terms.items()}


def test_stage1_distillation_pulls_the_student_onto_the_teacher_waypoints(configs, samples, tmp_path):
    # The random teacher's waypoints are not the ground truth, so L_gt would pull the other way:
    # this run isolates the distillation terms (vision, query, waypoint).
    student, teacher, batch = make_student(configs[0]), make_teacher(configs[1]), collate(samples)
    before = waypoint_error(student, teacher, batch, against_teacher=True)
    options = TrainOptions(steps=30, lr=1e-3, batch=4, checkpoint_every=NO_CHECKPOINTS, weights=LossWeights(gt=0.0))
    distill(student, teacher, samples, tmp_path / "s.pt", ("1",), options, metadata={})
    assert before / waypoint_error(student, teacher, batch, against_teacher=True) >= 3.0


def test_stage1_with_every_term_learns_the_ground_truth(configs, samples, tmp_path):
    student, teacher, batch = make_student(configs[0]), make_teacher(configs[1]), collate(samples)
    before = waypoint_error(student, teacher, batch, against_teacher=False)
    options = TrainOptions(steps=30, lr=3e-3, batch=4, checkpoint_every=NO_CHECKPOINTS)
    result = distill(student, teacher, samples, tmp_path / "s.pt", ("1",), options, metadata={})
    assert before / waypoint_error(student, teacher, batch, against_teacher=False) >= 2.0
    assert [r.step for r in result.history] == list(range(1, 31))
    assert set(result.history[0].terms) == {"gt", "vision", "query", "waypoint"}


def test_stage2_lowers_the_kl_to_the_teacher_and_the_ground_truth_loss(configs, samples, tmp_path):
    student, teacher, batch = make_student(configs[0]), make_teacher(configs[1], opinionated=True), collate(samples)
    options = TrainOptions(steps=20, lr=1e-2, batch=4, checkpoint_every=NO_CHECKPOINTS)
    before = eval_terms("2", student, teacher, batch, options)
    driving_before = {k: v.clone() for k, v in student.state_dict().items() if k.startswith(("vision.", "driving."))}
    distill(student, teacher, samples, tmp_path / "s.pt", ("2",), options, metadata={})
    after = eval_terms("2", student, teacher, batch, options)
    assert before["kl"] / after["kl"] >= 1.6
    assert before["language_gt"] / after["language_gt"] >= 1.5
    driving_after = {k: v for k, v in student.state_dict().items() if k in driving_before}
    assert all(torch.equal(driving_before[k], driving_after[k]) for k in driving_before)  # frozen in stage 2


def test_onpolicy_lowers_the_kl_on_the_students_own_rollouts(configs, samples, tmp_path):
    student, teacher, batch = make_student(configs[0]), make_teacher(configs[1], opinionated=True), collate(samples)
    options = TrainOptions(steps=30, lr=1e-2, batch=4, checkpoint_every=NO_CHECKPOINTS, rollout_tokens=8)
    before = eval_terms("onpolicy", student, teacher, batch, options)  # KL on the rollouts it makes now
    result = distill(student, teacher, samples, tmp_path / "s.pt", ("onpolicy",), options, metadata={})
    after = eval_terms("onpolicy", student, teacher, batch, options)  # ... and on those it makes after
    assert after["kl"] <= 0.85 * before["kl"]
    assert all(r.terms["rollout_tokens"] >= 1 for r in result.history)


def test_a_resumed_run_continues_the_same_loss_trajectory(configs, samples, tmp_path):
    teacher = make_teacher(configs[1], opinionated=True)
    options = TrainOptions(steps=3, lr=3e-3, batch=4, checkpoint_every=NO_CHECKPOINTS, rollout_tokens=4)
    straight = distill(make_student(configs[0]), teacher, samples, tmp_path / "a.pt", ("1", "2", "onpolicy"),
                       options, metadata={})

    interrupted = tmp_path / "b.pt"
    distill(make_student(configs[0]), teacher, samples, interrupted, ("1", "2"), options, metadata={})
    # A run stopped at the end of stage 2 (3 steps), then one stopped inside on-policy (1 step).
    assert (load_state(state_path(interrupted))["stage"], load_state(state_path(interrupted))["step"]) == ("2", 3)
    first = distill(load_checkpoint(interrupted).model, teacher, samples, interrupted, ("1", "2", "onpolicy"),
                    TrainOptions(**{**options.__dict__, "steps": 1}), metadata={},
                    resume=load_state(state_path(interrupted)))
    rest = distill(load_checkpoint(interrupted).model, teacher, samples, interrupted, ("1", "2", "onpolicy"),
                   options, metadata={}, resume=load_state(state_path(interrupted)))

    expected = [(r.stage, r.step, r.loss) for r in straight.history if r.stage == "onpolicy"]
    resumed = [(r.stage, r.step, r.loss) for r in first.history + rest.history]
    assert [x[:2] for x in resumed] == [x[:2] for x in expected]
    assert [x[2] for x in resumed] == pytest.approx([x[2] for x in expected], rel=1e-6, abs=1e-7)


def test_a_distilled_checkpoint_exports_and_passes_parity(configs, samples, tmp_path):
    from rtvla_edge.exporters.bundle import export_bundle

    ckpt = tmp_path / "student.pt"
    options = TrainOptions(steps=2, lr=1e-3, batch=2, checkpoint_every=NO_CHECKPOINTS, rollout_tokens=4)
    distill(make_student(configs[0]), make_teacher(configs[1]), samples, ckpt, ("1", "2", "onpolicy"), options,
            metadata={"profile": "rtvla-tiny", "profile_source": "builtin"})
    meta = load_checkpoint(ckpt).metadata
    assert (meta["trained"], meta["stage"], meta["step"]) == (True, "onpolicy", 2)
    assert export_bundle(ckpt, tmp_path / "bundle", samples=1).report.passed
