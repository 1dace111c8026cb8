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


def init_random(config: ModelConfig, seed: int):
    """A seeded random model whose language decoder does not collapse into one repeated token.

    At the usual 0.02 init a tied-embedding decoder maps every token back onto itself, so greedy
    decoding of an untrained checkpoint repeats one id forever and a token-parity check between
    torch and ONNX would prove nothing. An untrained checkpoint exists to exercise the toolchain,
    so its decoder weights are drawn wide enough (unit-variance embeddings, 3/sqrt(fan_in) matrices)
    for greedy decoding to visit many tokens.
    """
    import torch

    torch.manual_seed(seed)
    model = build_model(config)
    decoder = model.decoder if isinstance(config, StudentConfig) else model.llm
    with torch.no_grad():
        for name, param in decoder.named_parameters():
            if name == "embed_tokens.weight":
                param.normal_(0.0, 1.0)
            elif param.ndim == 2:
                param.normal_(0.0, 3.0 / param.shape[1] ** 0.5)
    return model
