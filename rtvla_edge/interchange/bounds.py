"""The ranges a published decoder's dimensions lie in, shared by every source reader (config.json,
GGUF metadata): an absurd value (zero heads, a negative vocabulary, 10^12 layers) is refused by
name with the bound it broke, before any of it sizes a tensor or divides anything.

The bounds are far above every model published so far (Llama-3.1-405B: hidden 16,384, 126 layers,
128 heads, ffn 53,248, vocab 128,256; Gemma: vocab 262,144; long-context RoPE bases reach 1e8),
and far below what would exhaust a machine, so a real model is never refused by them.
"""

from __future__ import annotations

from rtvla_edge.core.errors import SourceFormatError
from rtvla_edge.core.schema import Int, Number

MAX_HIDDEN = 1 << 16
MAX_LAYERS = 1 << 10
MAX_HEADS = 1 << 10
MAX_FFN = 1 << 20
MAX_VOCAB = 1 << 22
MAX_ROPE_THETA = 1e12

HIDDEN = Int(1, MAX_HIDDEN + 1)
LAYERS = Int(1, MAX_LAYERS + 1)
HEADS = Int(1, MAX_HEADS + 1)
FFN = Int(1, MAX_FFN + 1)
VOCAB = Int(1, MAX_VOCAB + 1)
ROPE_THETA = Number(0.0, MAX_ROPE_THETA, open_low=True)
NORM_EPS = Number(0.0, 1.0, open_low=True)


def check_head_split(where: str, names: tuple[str, str, str], hidden: int, heads: int, kv_heads: int) -> None:
    """Attention splits `hidden` into `heads` and groups them into `kv_heads`: both must divide, or a
    head size computed as hidden // heads silently drops columns. `names`: the source's own field names."""
    if hidden % heads or heads % kv_heads:
        raise SourceFormatError(f"{where}: {names[0]} {hidden} must divide by {names[1]} {heads}, and that by "
                                f"{names[2]} {kv_heads}")
