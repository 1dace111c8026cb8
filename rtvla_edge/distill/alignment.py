"""Per-sample alignment of the answer spans of student and teacher (paper Sec. 3.4).

Both models share the tokenizer, but their chat templates put different prompt prefixes before the
same answer, so the same answer token sits at different positions in each sequence:

    student positions  [ . . . . a0 a1 a2 a3 _ _ ]           first valid answer position s0 = 4
    teacher positions  [ . . . . . . . a0 a1 a2 a3 _ ]        chat-template prefix t0 = 7 (k = 3 more)
    aligned pairs      (4, 7) (5, 8) (6, 9) (7, 10)          n = min(valid left in each) = 4

Per sample: locate the first valid answer position in the student's target mask (s0), drop the
teacher's chat-template prefix (every position before its first valid one, t0), and pair the two
from there for the maximum aligned length n, the shorter of the two remaining valid runs (a run
ends at the first invalid position: answers are contiguous and right-padded). A sample with no
valid position on either side contributes no pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class AlignedSpans:
    """The set of aligned positions M, flattened over the batch: pair j is
    (batch[j], student[j]) in the student's sequence and (batch[j], teacher[j]) in the teacher's."""

    batch: torch.Tensor  # (|M|,) int64
    student: torch.Tensor  # (|M|,) int64
    teacher: torch.Tensor  # (|M|,) int64


def align_answer_spans(student_mask: torch.Tensor, teacher_mask: torch.Tensor) -> AlignedSpans:
    """student_mask (B, Ts) bool, teacher_mask (B, Tt) bool: True at valid answer positions."""
    s0, s_run = _first_valid_run(student_mask)  # (B,), (B,)
    t0, t_run = _first_valid_run(teacher_mask)
    n = torch.minimum(s_run, t_run)  # (B,) maximum aligned length per sample
    batch = torch.repeat_interleave(torch.arange(len(n), device=n.device), n)  # (|M|,)
    offset = torch.arange(int(n.sum()), device=n.device) - torch.repeat_interleave(n.cumsum(0) - n, n)  # 0..n_b-1
    return AlignedSpans(batch, s0[batch] + offset, t0[batch] + offset)


def _first_valid_run(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T) bool -> first True position (B,) and the length of the run of Trues from it (B,).

    A row without a True gives (0, 0).
    """
    mask = mask.bool()
    first = mask.int().argmax(dim=1)  # (B,) index of the first True (0 when there is none)
    positions = torch.arange(mask.shape[1], device=mask.device)[None]  # (1, T)
    # Ones before `first`, the mask from there: the cumulative product stays 1 exactly until the
    # run ends, so its sum is first + run.
    ones_then_mask = torch.where(positions < first[:, None], 1, mask.int())  # (B, T)
    return first, ones_then_mask.cumprod(dim=1).sum(dim=1) - first
