"""phi_v and phi_q (paper Sec. 3.3-3.4): learnable maps from the student's widths to the teacher's.

They exist only for training: stage 1 trains them with the driving branch, and they are saved in
the training state next to the checkpoint, never in the student checkpoint (the deployed student
does not run them, and `export` loads a checkpoint with strict keys).
"""

from __future__ import annotations

from torch import nn

from rtvla_edge.core.config import StudentConfig, TeacherConfig


class FeatureProjections(nn.Module):
    def __init__(self, student: StudentConfig, teacher: TeacherConfig):
        super().__init__()
        teacher_width = teacher.llm.transformer.hidden  # V^T (projector output) and Q^T share it
        self.vision = nn.Linear(student.vision.width, teacher_width)  # phi_v: V^S (B, Ns, Dv) -> Dt
        self.query = nn.Linear(student.driving.transformer.hidden, teacher_width)  # phi_q: Q^S (B, Ms, D) -> Dt

    def forward(self, visual_tokens, query_outputs):
        return self.vision(visual_tokens), self.query(query_outputs)
