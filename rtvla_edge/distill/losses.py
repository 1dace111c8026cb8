"""The paper's training losses (Sec. 3.4), one pure function each, and their two weighted sums.

Notation as in the paper: S student, T teacher; H horizons, d = 2 coordinates; N visual tokens,
M query tokens, D widths. Every driving loss is written per sample in the paper; over a batch it
is the mean over samples, which (every sample having the same normaliser) is the mean over all
elements: the paper's 1/(H d) and 1/(N_s D_t) are exactly `reduction="mean"` per sample. The
language losses are instead token-normalised over the whole batch, as the paper says, so a longer
answer weighs more.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F

from rtvla_edge.core.errors import ConfigError
from rtvla_edge.distill.alignment import align_answer_spans
from rtvla_edge.distill.features import DrivingFeatures, TextStates


@dataclass(frozen=True)
class LossWeights:
    """lambda_g, lambda_v, lambda_q, lambda_w (L_driving), lambda_lgt, lambda_kl (L_language), tau.

    The paper gives no values; 1.0 everywhere is its objective with every term counted once, and
    tau = 1 distils the distribution the student's greedy decoding actually reads.
    """

    gt: float = 1.0
    vision: float = 1.0
    query: float = 1.0
    waypoint: float = 1.0
    language_gt: float = 1.0
    kl: float = 1.0
    temperature: float = 1.0


def parse_weights(items: Sequence[str]) -> LossWeights:
    """LossWeights from "name=value" strings (the CLI's --weight), over the defaults."""
    known = {f.name for f in dataclasses.fields(LossWeights)}
    values = {}
    for item in items:
        name, _, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = None
        if name not in known or number is None or not math.isfinite(number) or number < 0:
            raise ConfigError(f"loss weight {item!r}: expected NAME=VALUE with NAME one of {sorted(known)} and "
                              f"VALUE a finite number >= 0")
        values[name] = number
    if values.get("temperature", 1.0) == 0:
        raise ConfigError("loss weight temperature=0: the KL temperature must be > 0")
    return LossWeights(**values)


def pool_sequence(x: torch.Tensor, length: int) -> torch.Tensor:
    """A_length: adaptive average pooling along the sequence, (B, N, D) -> (B, length, D).

    Output i averages inputs [floor(i N / length), ceil((i + 1) N / length)), torch's adaptive
    pooling bins; with length > N (the tiny profiles' 8 teacher tokens for 32 student ones) each
    input is repeated, and length == N is the identity.
    """
    return F.adaptive_avg_pool1d(x.transpose(1, 2), length).transpose(1, 2)


def gt_loss(path, speed_waypoints, gt_path, gt_speed_waypoints) -> torch.Tensor:
    """L_gt = ||p^S - p^gt||^2 / (H_p d_p) + ||w^S - w^gt||^2 / (H_w d_w).

    path, gt_path (B, H_p, 2); speed_waypoints, gt_speed_waypoints (B, H_w, 2), metres.
    """
    return F.mse_loss(path, gt_path) + F.mse_loss(speed_waypoints, gt_speed_waypoints)


def vision_loss(projected_visual, teacher_visual) -> torch.Tensor:
    """L_vision = ||phi_v(V^S) - A_Ns(V^T)||^2 / (N_s D_t).

    projected_visual phi_v(V^S) (B, N_s, D_t); teacher_visual V^T (B, N_t, D_t).
    """
    return F.mse_loss(projected_visual, pool_sequence(teacher_visual, projected_visual.shape[1]))


def query_loss(projected_queries, teacher_queries) -> torch.Tensor:
    """L_query = ||phi_q(Q^S) - A_Ms(Q^T)||^2 / (M_s D_t).

    projected_queries phi_q(Q^S) (B, M_s, D_t); teacher_queries Q^T (B, M_t, D_t). The student's
    M_s = m + 20 + 10 query outputs are matched, as the paper writes, against the teacher's 30
    pooled to M_s, not position by position.
    """
    return F.mse_loss(projected_queries, pool_sequence(teacher_queries, projected_queries.shape[1]))


def waypoint_loss(path, speed_waypoints, teacher_path, teacher_speed_waypoints) -> torch.Tensor:
    """L_waypoint = ||p^S - A_Hp(p^T)||_1 / (H_p d_p) + ||w^S - A_Hw(w^T)||_1 / (H_w d_w).

    path (B, H_p^S, 2), teacher_path (B, H_p^T, 2); speed_waypoints (B, H_w^S, 2),
    teacher_speed_waypoints (B, H_w^T, 2), metres.
    """
    return (F.l1_loss(path, pool_sequence(teacher_path, path.shape[1]))
            + F.l1_loss(speed_waypoints, pool_sequence(teacher_speed_waypoints, speed_waypoints.shape[1])))


def language_gt_loss(logits, targets) -> torch.Tensor:
    """L_lgt = -1/|M| sum_{i in M} log P^S_i(l^gt_i), token-normalised over the batch.

    logits (|M|, V): the student's rows at the valid target positions M of the whole batch;
    targets (|M|,) int64: the ground-truth token at each.
    """
    return F.cross_entropy(logits, targets, reduction="mean")


def kl_loss(student_logits, teacher_logits, temperature: float) -> torch.Tensor:
    """L_kl = tau^2 / |M| sum_{i in M} KL(softmax(Z^T_i / tau) || softmax(Z^S_i / tau)).

    student_logits, teacher_logits (|M|, V): the rows at the aligned positions M of the whole
    batch. The tau^2 keeps the gradient's scale independent of tau (Hinton et al.).
    """
    log_p_student = F.log_softmax(student_logits / temperature, dim=-1)
    log_p_teacher = F.log_softmax(teacher_logits / temperature, dim=-1)
    kl = F.kl_div(log_p_student, log_p_teacher, log_target=True, reduction="sum")  # sum_i sum_v P^T (log P^T - log P^S)
    return temperature ** 2 * kl / student_logits.shape[0]


def sparse_kl_loss(student_logits, teacher_ids, teacher_logits, teacher_lse, temperature: float) -> torch.Tensor:
    """L_kl with the teacher known on a support K_i per row (stored top-k targets, `targets.py`).

    student_logits (|M|, V); teacher_ids (|M|, k) int64; teacher_logits (|M|, k) the raw Z^T at
    those ids; teacher_lse (|M|,) logsumexp(Z^T_i / tau) over the whole row. Then
    log P^T_i(v) = Z^T_iv / tau - lse_i is exact, and each kept term P^T (log P^T - log P^S) is the
    one `kl_loss` sums; the teacher's mass outside K_i is left out. With K_i the whole vocabulary
    this is `kl_loss` (the same terms, summed in another order).
    """
    log_p_teacher = teacher_logits / temperature - teacher_lse[:, None]  # (|M|, k)
    log_p_student = F.log_softmax(student_logits / temperature, dim=-1).gather(1, teacher_ids)  # (|M|, k)
    kl = (log_p_teacher.exp() * (log_p_teacher - log_p_student)).sum()
    return temperature ** 2 * kl / student_logits.shape[0]


def driving_loss(student: DrivingFeatures, teacher: DrivingFeatures, gt_path, gt_speed_waypoints,
                 w: LossWeights) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_driving = lambda_g L_gt + lambda_v L_vision + lambda_q L_query + lambda_w L_waypoint.

    `student` holds the projected features phi_v(V^S), phi_q(Q^S). Returns the total and the
    unweighted terms (detached, for logging).
    """
    terms = {
        "gt": gt_loss(student.path, student.speed_waypoints, gt_path, gt_speed_waypoints),
        "vision": vision_loss(student.visual, teacher.visual),
        "query": query_loss(student.queries, teacher.queries),
        "waypoint": waypoint_loss(student.path, student.speed_waypoints, teacher.path, teacher.speed_waypoints),
    }
    total = w.gt * terms["gt"] + w.vision * terms["vision"] + w.query * terms["query"] + w.waypoint * terms["waypoint"]
    return total, {k: v.detach() for k, v in terms.items()}


def language_loss(student: TextStates, teacher: TextStates,
                  w: LossWeights) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_language = lambda_lgt L_lgt + lambda_kl L_kl.

    L_lgt runs over the student's valid target positions; L_kl over the positions where the
    student's and the teacher's answer spans align (`align_answer_spans`), a subset of those
    (equal when both sequences hold the whole answer). The student's logits are computed once,
    at its valid positions, and the aligned ones picked from them.
    """
    batch, positions = student.target_mask.nonzero(as_tuple=True)  # row-major: sample, then position
    rows = student.logits_at(batch, positions)  # (|M_s|, V)
    spans = align_answer_spans(student.target_mask, teacher.target_mask)
    row_of = student.target_mask.flatten().cumsum(0) - 1  # flat (sample, position) -> its row in `rows`
    aligned = rows[row_of[spans.batch * student.target_mask.shape[1] + spans.student]]  # (|M|, V)
    if hasattr(teacher, "kl_from"):  # stored targets (`targets.CachedTeacherText`) compute their own KL
        kl = teacher.kl_from(aligned, spans.batch, spans.teacher, w.temperature)
    else:
        kl = kl_loss(aligned, teacher.logits_at(spans.batch, spans.teacher), w.temperature)
    terms = {"language_gt": language_gt_loss(rows, student.targets[batch, positions]), "kl": kl}
    total = w.language_gt * terms["language_gt"] + w.kl * terms["kl"]
    return total, {k: v.detach() for k, v in terms.items()}


def aligned_kl_loss(student: TextStates, teacher: TextStates, temperature: float) -> torch.Tensor:
    """L_kl over the aligned answer spans alone: the objective of on-policy fine-tuning."""
    spans = align_answer_spans(student.target_mask, teacher.target_mask)
    return kl_loss(student.logits_at(spans.batch, spans.student), teacher.logits_at(spans.batch, spans.teacher),
                   temperature)
