"""Each loss of the paper's Sec. 3.4 against a value computed by hand on small tensors."""

from __future__ import annotations

import math

import pytest
import torch

from rtvla_edge.core.errors import ConfigError
from rtvla_edge.distill.alignment import align_answer_spans
from rtvla_edge.distill.features import DrivingFeatures, TextStates
from rtvla_edge.distill.losses import (
    LossWeights,
    driving_loss,
    gt_loss,
    kl_loss,
    language_gt_loss,
    language_loss,
    parse_weights,
    pool_sequence,
    query_loss,
    vision_loss,
    waypoint_loss,
)


def t(rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float32)


def test_pool_sequence_averages_torch_adaptive_bins():
    x = t([[[1, 2], [3, 4], [5, 6]]])  # (1, 3, 2): bins of 3 -> 2 are [0, 2) and [1, 3)
    assert torch.equal(pool_sequence(x, 2), t([[[2, 3], [4, 5]]]))
    assert torch.equal(pool_sequence(t([[[1], [3]]]), 4), t([[[1], [1], [3], [3]]]))  # 2 -> 4 repeats
    assert torch.equal(pool_sequence(x, 3), x)  # same length: identity


def test_gt_loss_is_mse_normalised_by_horizon_times_dims():
    path, gt_path = torch.zeros(1, 2, 2), t([[[1, 2], [3, 0]]])  # (1 + 4 + 9 + 0) / (2 * 2) = 3.5
    speed, gt_speed = t([[[1, 1]]]), t([[[0, 3]]])  # (1 + 4) / (1 * 2) = 2.5
    assert gt_loss(path, speed, gt_path, gt_speed).item() == pytest.approx(6.0)
    # Over a batch: the mean of the per-sample losses (here 6.0 and 0).
    assert gt_loss(torch.cat([path, gt_path]), torch.cat([speed, gt_speed]), torch.cat([gt_path, gt_path]),
                   torch.cat([gt_speed, gt_speed])).item() == pytest.approx(3.0)


def test_vision_loss_pools_the_teacher_to_the_student_length():
    student = torch.zeros(1, 2, 2)  # phi_v(V^S): N_s = 2, D_t = 2
    teacher = t([[[1, 2], [3, 4], [5, 6]]])  # V^T: N_t = 3 -> pooled [[2, 3], [4, 5]]
    assert vision_loss(student, teacher).item() == pytest.approx((4 + 9 + 16 + 25) / (2 * 2))
    student = t([[[1], [0]]])
    teacher = t([[[1], [3], [5], [7]]])  # 4 -> 2: [2, 6]
    assert vision_loss(student, teacher).item() == pytest.approx(((1 - 2) ** 2 + 6 ** 2) / 2)


def test_query_loss_pools_fewer_teacher_queries_up_to_more_student_ones():
    student = torch.zeros(1, 4, 1)  # M_s = 4 > M_t = 2, as the student's m + 30 against the teacher's 30
    teacher = t([[[2], [4]]])  # pooled to 4: [2, 2, 4, 4]
    assert query_loss(student, teacher).item() == pytest.approx((4 + 4 + 16 + 16) / 4)


def test_waypoint_loss_is_l1_against_the_teacher_pooled_to_the_student_horizon():
    path = torch.zeros(1, 2, 2)
    teacher_path = t([[[1, 1], [3, 3], [-1, 5], [1, 7]]])  # 4 -> 2: [[2, 2], [0, 6]]: (2 + 2 + 0 + 6) / 4
    speed = t([[[1, 0]]])
    teacher_speed = t([[[0, 0], [2, 2]]])  # 2 -> 1: [[1, 1]]: (0 + 1) / 2
    assert waypoint_loss(path, speed, teacher_path, teacher_speed).item() == pytest.approx(2.5 + 0.5)


def test_language_gt_loss_is_token_mean_cross_entropy():
    logits = t([[0, 0, 0], [0, math.log(3), 0]])  # softmax rows: uniform; [1/5, 3/5, 1/5]
    targets = torch.tensor([2, 1])
    expected = (math.log(3) + math.log(5 / 3)) / 2
    assert language_gt_loss(logits, targets).item() == pytest.approx(expected)


def test_kl_loss_direction_temperature_and_token_normalisation():
    teacher = t([[0, 0], [1, 2]])  # row 0: P^T = [1/2, 1/2]
    student = t([[0, math.log(3)], [1, 2]])  # row 0: P^S = [1/4, 3/4]; row 1 equals the teacher
    kl_row0 = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)  # KL(P^T || P^S), not the reverse
    assert kl_loss(student, teacher, 1.0).item() == pytest.approx(kl_row0 / 2)
    q = [1 / (1 + math.sqrt(3)), math.sqrt(3) / (1 + math.sqrt(3))]  # softmax([0, ln 3] / 2)
    kl_row0_tau2 = 0.5 * math.log(0.5 / q[0]) + 0.5 * math.log(0.5 / q[1])
    assert kl_loss(student, teacher, 2.0).item() == pytest.approx(2.0 ** 2 * kl_row0_tau2 / 2)


def test_alignment_pairs_answer_spans_whose_prefixes_differ_by_k():
    k = 3
    student = torch.tensor([[0, 0, 1, 1, 1, 0, 0, 0],
                            [0, 0, 1, 1, 0, 0, 0, 0],
                            [0, 0, 0, 0, 0, 0, 0, 0]], dtype=torch.bool)  # sample 2: no answer at all
    teacher = torch.zeros(3, 11, dtype=torch.bool)
    teacher[0, 2 + k:5 + k] = True  # the same 3-token answer, k positions later
    teacher[1, 2 + k + 1:2 + k + 5] = True  # per sample: one more prefix token, and a longer valid run
    teacher[2, 4:6] = True
    spans = align_answer_spans(student, teacher)
    pairs = list(zip(spans.batch.tolist(), spans.student.tolist(), spans.teacher.tolist()))
    assert pairs == [(0, 2, 5), (0, 3, 6), (0, 4, 7),  # n = 3
                     (1, 2, 6), (1, 3, 7)]  # n = min(2 student, 4 teacher) = 2; sample 2 adds none


def text_states(rows, mask, targets=None) -> TextStates:
    """TextStates whose head is the identity: the hidden rows are the logits."""
    rows = t(rows)
    targets = torch.zeros(rows.shape[:2], dtype=torch.int64) if targets is None else torch.tensor(targets)
    return TextStates(rows, targets, torch.tensor(mask, dtype=torch.bool), head=lambda h: h)


def test_language_loss_aligns_before_the_kl_and_uses_the_student_mask_for_ce():
    # Student: 1 prompt position, then a 2-token answer. Teacher: k = 2 more prefix positions,
    # whose rows are garbage that a misaligned KL would pick up.
    student = text_states([[[5, 5, 5], [0, 0, 0], [0, math.log(3), 0]]], [[0, 1, 1]], targets=[[0, 2, 1]])
    teacher = text_states([[[9, -9, 0], [9, -9, 0], [0, 0, 9], [0, 0, 0], [0, 0, math.log(2)]]], [[0, 0, 0, 1, 1]])
    total, terms = language_loss(student, teacher, LossWeights(language_gt=2.0, kl=0.5))
    expected_ce = (math.log(3) + math.log(5 / 3)) / 2
    expected_kl = kl_loss(t([[0, 0, 0], [0, math.log(3), 0]]), t([[0, 0, 0], [0, 0, math.log(2)]]), 1.0).item()
    assert terms["language_gt"].item() == pytest.approx(expected_ce)
    assert terms["kl"].item() == pytest.approx(expected_kl)
    assert total.item() == pytest.approx(2.0 * expected_ce + 0.5 * expected_kl)


def test_driving_loss_weights_each_term():
    g = torch.Generator().manual_seed(0)

    def feats(n_visual, n_query):
        return DrivingFeatures(torch.randn(2, 20, 2, generator=g), torch.randn(2, 10, 2, generator=g),
                               torch.randn(2, n_visual, 4, generator=g), torch.randn(2, n_query, 4, generator=g))

    student, teacher = feats(6, 8), feats(3, 5)
    gt_path, gt_speed = torch.randn(2, 20, 2, generator=g), torch.randn(2, 10, 2, generator=g)
    w = LossWeights(gt=0.5, vision=2.0, query=3.0, waypoint=4.0)
    total, terms = driving_loss(student, teacher, gt_path, gt_speed, w)
    assert terms["gt"] == gt_loss(student.path, student.speed_waypoints, gt_path, gt_speed)
    assert terms["vision"] == vision_loss(student.visual, teacher.visual)
    assert terms["query"] == query_loss(student.queries, teacher.queries)
    assert terms["waypoint"] == waypoint_loss(student.path, student.speed_waypoints, teacher.path, teacher.speed_waypoints)
    expected = 0.5 * terms["gt"] + 2.0 * terms["vision"] + 3.0 * terms["query"] + 4.0 * terms["waypoint"]
    assert total.item() == pytest.approx(expected.item())


def test_parse_weights():
    assert parse_weights(["gt=0", "temperature=2"]) == LossWeights(gt=0.0, temperature=2.0)
    for bad in ("nope=1", "gt", "gt=x", "kl=-1", "temperature=0", "vision=nan"):
        with pytest.raises(ConfigError):
            parse_weights([bad])
