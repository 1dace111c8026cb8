"""Each stage's gradient reaches exactly the parameters it trains: nothing frozen gets one."""

from __future__ import annotations

import pytest
import torch

from rtvla_edge.distill.data import collate
from rtvla_edge.distill.projections import FeatureProjections
from rtvla_edge.distill.schedule import TrainOptions, set_trainable, stage_plan
from rtvla_edge.distill.steps import STEP_LOSSES, rollout_mask
from tests.distill.conftest import make_student, make_teacher

TRAINED_PREFIXES = {"1": ("vision.", "driving.", "phi."), "2": ("resampler.", "decoder."),
                    "onpolicy": ("resampler.", "decoder.")}


@pytest.mark.parametrize("stage", ["1", "2", "onpolicy"])
def test_gradients_reach_only_the_stage_parameters(stage, configs, samples):
    student, teacher = make_student(configs[0]), make_teacher(configs[1])
    teacher.requires_grad_(False)  # as the trainer freezes it; the steps also run it under no_grad
    projections = FeatureProjections(*configs)
    set_trainable(stage, student, projections)
    loss, _ = STEP_LOSSES[stage](student, teacher, projections, collate(samples[:2]), TrainOptions(rollout_tokens=4))
    loss.backward()

    params = {**{f"{n}": p for n, p in student.named_parameters()},
              **{f"phi.{n}": p for n, p in projections.named_parameters()}}
    trained = {n for n in params if n.startswith(TRAINED_PREFIXES[stage])}
    assert trained and len(trained) < len(params)
    without_gradient = [n for n in trained if params[n].grad is None or not bool(params[n].grad.abs().sum() > 0)]
    assert without_gradient == []
    leaked = [n for n in params.keys() - trained if params[n].grad is not None and bool(params[n].grad.abs().sum() > 0)]
    assert leaked == []
    assert all(p.grad is None for p in teacher.parameters())


def test_stage_plan():
    assert stage_plan("all") == ("1", "2", "onpolicy")
    assert stage_plan("2") == ("2",)


def test_rollout_mask_keeps_tokens_through_the_first_stop():
    tokens = torch.tensor([[5, 7, 2, 2, 2], [5, 6, 7, 8, 9], [3, 5, 3, 3, 3]])
    assert rollout_mask(tokens, (2, 3)).tolist() == [[True, True, True, False, False], [True] * 5,
                                                     [True, False, False, False, False]]
