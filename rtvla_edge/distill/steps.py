"""The loss one training step computes, per stage: (student, teacher, phi, batch, options) -> (loss, terms).

With a vocabulary (`distill --vocab`) the language steps score only the kept ids (`restrict.py`).
Stages 1 and 2 read the teacher's stored targets instead when the batch carries them (`targets.py`).
The teacher runs without gradients in every stage; so does whatever a stage keeps frozen, which
both saves the memory of its activations and guarantees it cannot receive a gradient.
"""

from __future__ import annotations

import torch

from rtvla_edge.distill.features import (
    DrivingFeatures,
    student_prompt,
    student_text_states,
    teacher_driving_features,
    teacher_text_states,
)
from rtvla_edge.distill.losses import aligned_kl_loss, driving_loss, language_loss
from rtvla_edge.distill.restrict import VocabRestriction
from rtvla_edge.distill.schedule import TrainOptions
from rtvla_edge.distill.targets import CachedTeacherText, cached_driving_features
from rtvla_edge.models.decoder import greedy_generate

Terms = dict[str, torch.Tensor]


def driving_step(student, teacher, projections, batch, options: TrainOptions,
                 vocab: VocabRestriction | None = None) -> tuple[torch.Tensor, Terms]:
    """Stage 1: L_driving on the student's driving outputs and projected V^S, Q^S."""
    out = student(batch["image"], batch["speed"], batch["target_points"])
    visual, queries = projections(out["visual_tokens"], out["query_outputs"])
    mine = DrivingFeatures(out["path"], out["speed_waypoints"], visual, queries)
    if "teacher_queries" in batch:  # stored teacher targets (`targets.py`): no teacher forward
        theirs = cached_driving_features(batch)
    else:
        theirs = teacher_driving_features(teacher, batch["teacher_image"], batch["speed"], batch["target_points"])
    return driving_loss(mine, theirs, batch["path"], batch["speed_waypoints"], options.weights)


def language_step(student, teacher, projections, batch, options: TrainOptions,
                  vocab: VocabRestriction | None = None) -> tuple[torch.Tensor, Terms]:
    """Stage 2: L_language, both models teacher-forced on the ground-truth commentary."""
    answer, mask = batch["commentary_ids"], batch["commentary_mask"]
    mine = student_text_states(student, frozen_visual_tokens(student, batch["image"]), answer, mask)
    if "teacher_answer_ids" in batch:  # stored teacher targets (never with a vocabulary: distill_files)
        theirs = CachedTeacherText(batch)
    else:
        theirs = teacher_text_states(teacher, batch["teacher_image"], batch["speed"], batch["target_points"], answer,
                                     mask)
    if vocab is not None:
        mine, theirs = vocab.text_states(mine), vocab.text_states(theirs)
    return language_loss(mine, theirs, options.weights)


def onpolicy_step(student, teacher, projections, batch, options: TrainOptions,
                  vocab: VocabRestriction | None = None) -> tuple[torch.Tensor, Terms]:
    """On-policy fine-tuning: the student decodes greedily; both models score that rollout; L_kl over it."""
    visual = frozen_visual_tokens(student, batch["image"])
    rollout, mask = student_rollout(student, visual, options.rollout_tokens or student.cfg.language.max_new_tokens,
                                    keep_ids=None if vocab is None else vocab.ids)
    mine = student_text_states(student, visual, rollout, mask)
    theirs = teacher_text_states(teacher, batch["teacher_image"], batch["speed"], batch["target_points"], rollout, mask)
    if vocab is not None:
        mine, theirs = vocab.text_states(mine), vocab.text_states(theirs)
    kl = aligned_kl_loss(mine, theirs, options.weights.temperature)
    return kl, {"kl": kl.detach(), "rollout_tokens": mask.sum(dim=1).float().mean()}


STEP_LOSSES = {"1": driving_step, "2": language_step, "onpolicy": onpolicy_step}


@torch.no_grad()
def frozen_visual_tokens(student, image) -> torch.Tensor:
    """V^S (B, N, Dv) from the frozen vision encoder (the language branch's only input)."""
    return student.vision(student.normalize(image))


@torch.no_grad()
def student_rollout(student, visual_tokens, max_new_tokens: int,
                    keep_ids: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy commentary as deployed (KV-cached; over the kept ids of a vocabulary when given),
    as (ids (B, R), `rollout_mask`)."""
    latents = student.resampler(visual_tokens)
    stop_ids = student.cfg.language.stop_ids
    prompt = student_prompt(student, visual_tokens.shape[0], visual_tokens.device)
    tokens = greedy_generate(student.decoder, latents, prompt, max_new_tokens, stop_ids, keep_ids=keep_ids).tokens
    return tokens, rollout_mask(tokens, stop_ids)


def rollout_mask(tokens: torch.Tensor, stop_ids: tuple[int, ...]) -> torch.Tensor:
    """(B, R) ids -> (B, R) bool: every token up to and including a sample's first stop id.

    The stop token stays in: whether to stop there is part of what the teacher judges. The
    repeated stop ids after it are padding.
    """
    stops = torch.isin(tokens, torch.tensor(stop_ids, device=tokens.device)).int()
    return (stops.cumsum(dim=1) - stops) == 0  # no stop strictly before
