"""The precision ladder as data: names, what each means per graph, and which targets run it well.

    fp32  the reference: graphs as exported
    fp16  GPU targets: fp16 weights and activations, norms, softmax and residual sums kept fp32
    int8  driving graph static QDQ (U8 activations, S8 weights, calibrated on frames);
          resampler and decoder weights 8-bit MatMulNBits (accuracy_level 4), LM head included
    int4  driving graph as int8; resampler as int8; decoder MatMuls and LM head 4-bit MatMulNBits
          (block 32), the token embedding read from the LM head's 4-bit table
    auto  measured per graph on this machine: the fastest that passes the user's tolerance
"""

from __future__ import annotations

from rtvla_edge.errors import PrecisionError

PRECISIONS = ("fp32", "fp16", "int8", "int4")
CHOICES = PRECISIONS + ("auto",)
GRAPHS = ("driving", "resampler", "decoder")

# Per bundle precision, the precision of each student graph. The resampler runs once per
# commentary on 512 visual tokens: 4 bits would save ~1 MB and buy no time, so it stays at int8.
GRAPH_PRECISION = {
    "fp32": {"driving": "fp32", "resampler": "fp32", "decoder": "fp32"},
    "fp16": {"driving": "fp16", "resampler": "fp16", "decoder": "fp16"},
    "int8": {"driving": "int8", "resampler": "int8", "decoder": "int8"},
    "int4": {"driving": "int8", "resampler": "int8", "decoder": "int4"},
}

GPU_PROVIDERS = ("cuda", "tensorrt", "CUDAExecutionProvider", "TensorrtExecutionProvider")


def check_precision(precision: str) -> str:
    if precision not in CHOICES:
        raise PrecisionError(f"unknown precision {precision!r}: expected one of {', '.join(CHOICES)}")
    return precision


def check_target(precision: str, target_name: str, providers: tuple[str, ...]) -> None:
    """fp16 needs a GPU provider: onnxruntime's CPU provider has few fp16 kernels and inserts casts
    around the rest, so an fp16 bundle runs slower there than fp32 and gains nothing."""
    if precision == "fp16" and not any(p in GPU_PROVIDERS for p in providers):
        raise PrecisionError(
            f"precision fp16 targets a GPU (cuda, tensorrt); target {target_name!r} runs on {list(providers)}, "
            f"where fp16 runs slower than fp32 (onnxruntime's CPU provider casts around most fp16 ops). "
            f"Use --precision int8 or int4 for a CPU, or --target cuda/tensorrt")
