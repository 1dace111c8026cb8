"""PyTorch reference models: the RT-VLA student and a SimLingo-shaped teacher."""

from __future__ import annotations

from rtvla_edge.config import ModelConfig, StudentConfig, TeacherConfig


def build_model(config: ModelConfig):
    """A randomly initialised model of the architecture `config` describes (eval mode)."""
    if isinstance(config, StudentConfig):
        from rtvla_edge.models.student import RTVLAStudent

        return RTVLAStudent(config).eval()
    if isinstance(config, TeacherConfig):
        from rtvla_edge.models.teacher import SimLingoTeacher

        return SimLingoTeacher(config).eval()
    raise TypeError(f"expected a StudentConfig or TeacherConfig, found {type(config).__name__}")
