"""The two-stage schedule and on-policy fine-tuning (paper Sec. 3.4-3.5): what each stage trains.

    stage 1    vision encoder + driving branch + phi_v, phi_q   with L_driving
    stage 2    resampler + language decoder                     with L_language (teacher-forced)
    onpolicy   resampler + language decoder                     with L_kl on the student's own greedy rollouts

The teacher is frozen throughout. Stages 2 and onpolicy keep the whole driving branch frozen,
vision encoder included: the paper freezes it "to provide stable visual features", and the
deployed driving graph must not change under the language branch's training.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import nn

from rtvla_edge.distill.losses import LossWeights
from rtvla_edge.distill.projections import FeatureProjections
from rtvla_edge.models.student import RTVLAStudent

STAGES = ("1", "2", "onpolicy")
STAGE_CHOICES = (*STAGES, "all")


@dataclass(frozen=True)
class TrainOptions:
    steps: int = 1000  # per stage
    lr: float = 1e-4
    batch: int = 8
    checkpoint_every: int = 100  # steps; the end of every stage is always checkpointed
    log_every: int = 10  # steps between progress lines
    seed: int = 0  # student and phi initialisation, batch order
    rollout_tokens: int | None = None  # on-policy rollout length; None: the student's max_new_tokens
    weights: LossWeights = field(default_factory=LossWeights)
    vocab_sha256: str | None = None  # `--vocab`: the language losses run over that vocabulary's ids


def stage_plan(stage: str) -> tuple[str, ...]:
    """`--stage` -> the stages to run, in order."""
    return STAGES if stage == "all" else (stage,)


def trained_modules(stage: str, student: RTVLAStudent, projections: FeatureProjections) -> list[nn.Module]:
    if stage == "1":
        return [student.vision, student.driving, projections]
    return [student.resampler, student.decoder]


def set_trainable(stage: str, student: RTVLAStudent, projections: FeatureProjections) -> list[nn.Parameter]:
    """Freeze the student and phi, unfreeze what `stage` trains; its parameters, in a fixed order
    (the order an optimiser's saved state refers to)."""
    student.requires_grad_(False)
    projections.requires_grad_(False)
    modules = trained_modules(stage, student, projections)
    for module in modules:
        module.requires_grad_(True)
    return [p for module in modules for p in module.parameters()]
