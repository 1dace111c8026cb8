"""PyTorch reference models: the RT-VLA student and a SimLingo-shaped teacher."""

from __future__ import annotations

from rtvla_edge.core.config import ModelConfig, StudentConfig, TeacherConfig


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

    At the usual 0.02 init every decoder layer is a near-identity, so the last hidden state is the
    input token's own embedding and greedy decoding repeats one id forever: a token-parity check
    between torch and ONNX would then prove nothing. An untrained checkpoint exists to exercise the
    toolchain, so the decoder's matrices are drawn at 2/sqrt(fan_in), which makes each layer move
    the residual stream; embeddings stay at 0.02, which keeps logits small (|logit| < 3), so fp32
    rounding stays far inside the parity tolerance.
    """
    import torch

    torch.manual_seed(seed)
    model = build_model(config)
    decoder = model.decoder if isinstance(config, StudentConfig) else model.llm
    with torch.no_grad():
        for name, param in decoder.named_parameters():
            if param.ndim == 2 and name != "embed_tokens.weight" and not name.startswith("lm_head"):
                param.normal_(0.0, 2.0 / param.shape[1] ** 0.5)
    return model


def build_for_loading(config: ModelConfig):
    """`build_model` without drawing the random weights a load overwrites at once.

    The constructors initialise every weight twice (torch's default, then `init_small_normal`):
    for the 939M-parameter teacher that is ~1.9G random draws for nothing when a checkpoint is
    loaded next. Here torch.nn.init's in-place initialisers do nothing during the build, so
    parameters hold uninitialised memory until `load_state_dict(strict=True)` fills every one of
    them; non-persistent buffers (RoPE tables, pixel statistics) are computed by the constructors as
    usual, since they come from tensor arithmetic, not torch.nn.init.
    """
    import torch

    init = torch.nn.init
    names = [name for name in dir(init) if name.endswith("_") and not name.startswith("_")
             and callable(getattr(init, name))]
    saved = {name: getattr(init, name) for name in names}
    for name in names:
        setattr(init, name, _keep_tensor)
    try:
        return build_model(config)
    finally:
        for name, fn in saved.items():
            setattr(init, name, fn)


def _keep_tensor(tensor, *args, **kwargs):
    return tensor
