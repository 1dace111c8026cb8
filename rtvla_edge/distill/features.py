"""What each model contributes to distillation, read off the reference models' public parts.

Driving (stage 1): the teacher's vision-only pass, as `SimLingoTeacher.forward` runs it, keeping
the two intermediate tensors the paper distils:

    V^T  image embeds, the projector's output that enters the LLM     (B, tiles * tokens_per_tile, Dt)
    Q^T  the final hidden states of the 30 waypoint queries             (B, 30, Dt)
         (after the LLM's last RMSNorm: exactly what the waypoint heads read)

Language (stage 2, on-policy): each model teacher-forced on its own prompt followed by the same
answer tokens, keeping the final hidden states of its text positions (not of the embedding
prefix) and its LM head; logits are computed only at the positions a loss reads, since a
151,655-wide row per position of every prompt would dominate the memory of a batch:

    student text: [prompt (P); answer (T)]                    after [a^k latents]
    teacher text: [speed text (S); prompt (P); answer (T)]     after [image embeds; target-point tokens]

Text position i predicts text token i + 1, so the student's answer is predicted from position
P - 1 on and the teacher's from S + P - 1 on: the teacher's chat-template prefix is S tokens
longer (S varies with the speed's digits), which `alignment.align_answer_spans` undoes per sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from rtvla_edge.models.student import RTVLAStudent
from rtvla_edge.models.teacher import SimLingoTeacher


@dataclass
class DrivingFeatures:
    """One model's distillation view of a batch; the student's features are already projected (phi)."""

    path: torch.Tensor  # (B, Hp, 2) m
    speed_waypoints: torch.Tensor  # (B, Hw, 2) m
    visual: torch.Tensor  # (B, N, Dt)
    queries: torch.Tensor  # (B, M, Dt)


@dataclass
class TextStates:
    hidden: torch.Tensor  # (B, T_text - 1, D): position i predicts text token i + 1
    targets: torch.Tensor  # (B, T_text - 1): text token i + 1
    target_mask: torch.Tensor  # (B, T_text - 1) bool: True where the target is a valid answer token
    head: Callable[[torch.Tensor], torch.Tensor]  # (..., D) -> (..., V) logits

    def logits_at(self, batch: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """Logits (n, V) at the n positions (batch[j], positions[j])."""
        return self.head(self.hidden[batch, positions])


@torch.no_grad()
def teacher_driving_features(teacher: SimLingoTeacher, image, speed, target_points) -> DrivingFeatures:
    """The teacher's vision-only pass (`SimLingoTeacher.forward`), keeping V^T and Q^T."""
    visual = teacher.image_embeds(image)  # V^T (B, Nt, Dt)
    ids = teacher.prompt_ids(speed, commentary=False)
    x = torch.cat([visual, teacher.wp_encoder(target_points), teacher.llm.embed_tokens(ids),
                   teacher.query_embeds(ids.shape[0])], dim=1)  # (B, S, Dt)
    hidden, _ = teacher.llm.hidden_states(x)
    queries = hidden[:, -teacher.num_queries:]  # Q^T (B, 30, Dt)
    waypoints = teacher.waypoints(queries)
    return DrivingFeatures(waypoints["path"], waypoints["speed_waypoints"], visual, queries)


def student_prompt(student: RTVLAStudent, batch: int, device) -> torch.Tensor:
    """The student's commentary prompt (B, P): its chat template around the question."""
    return torch.tensor(student.cfg.language.prompt_ids, dtype=torch.int64, device=device).expand(batch, -1)


def student_text_states(student: RTVLAStudent, visual_tokens, answer_ids, answer_mask) -> TextStates:
    """The student over [prompt; answer] after its resampled latents a^k.

    answer_ids (B, T) int64 and answer_mask (B, T) bool (True on each sample's answer prefix).
    """
    prompt = student_prompt(student, answer_ids.shape[0], answer_ids.device)
    latents = student.resampler(visual_tokens)  # (B, k, Dd)
    return _text_states(student.decoder, latents, prompt, answer_ids, answer_mask, head=student.decoder.logits)


@torch.no_grad()
def teacher_text_states(teacher: SimLingoTeacher, image, speed, target_points, answer_ids, answer_mask) -> TextStates:
    """The teacher over [speed text; commentary prompt; answer] after its image and target-point
    tokens: SimLingo's commentary layout, teacher-forced on the answer (as the student is)."""
    prompt = teacher.prompt_ids(speed, commentary=True)  # (B, S + P)
    prefix = teacher.prefix_embeds(image, target_points)  # (B, Nt + 2, Dt)
    # Its logits are computed later, at the aligned positions: under no_grad too, so that they
    # never carry a gradient into the frozen teacher.
    return _text_states(teacher.llm, prefix, prompt, answer_ids, answer_mask, head=torch.no_grad()(teacher.llm.logits))


def _text_states(decoder, prefix_embeds, prompt, answer_ids, answer_mask, head) -> TextStates:
    text = torch.cat([prompt, answer_ids], dim=1)  # (B, T_text)
    x = torch.cat([prefix_embeds, decoder.embed_tokens(text)], dim=1)  # (B, K + T_text, D)
    hidden, _ = decoder.hidden_states(x)  # causal: the padding after an answer cannot reach it
    before = torch.zeros(prompt.shape[0], prompt.shape[1] - 1, dtype=torch.bool, device=prompt.device)
    # The last text position predicts no text token, so it is dropped.
    return TextStates(hidden[:, prefix_embeds.shape[1]:-1], text[:, 1:], torch.cat([before, answer_mask], dim=1), head)
