"""The precision ladder as data: names, what each means per graph, and which targets run it well.

    fp32  the reference: graphs as exported
    fp16  GPU targets: fp16 weights and activations, norms, softmax and residual sums kept fp32
    int8  driving graph static QDQ (U8 activations, S8 weights, calibrated on frames);
          resampler and decoder weights 8-bit MatMulNBits (accuracy_level 4), LM head included
    int4  driving graph as int8; resampler as int8; decoder MatMuls and LM head 4-bit MatMulNBits
          (block 32), the token embedding read from the LM head's 4-bit table
    auto  measured per graph on this machine: the fastest that passes the user's tolerance

The int8 driving graph's weights take 8 bits or 7 (INT8_WEIGHTS): 8-bit weights overflow the int16
sums of onnxruntime's AVX2 int8 kernels (runtime/cpu.py), 7-bit ones run exactly on every x86 CPU.
"""

from __future__ import annotations

from rtvla_edge.core.errors import PrecisionError
from rtvla_edge.runtime.cpu import cpu_int8_support, saturates_8bit_weights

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

# auto: 7-bit where this CPU's int8 kernels saturate 8-bit weights, else 8-bit; 7bit: portable to any
# x86 CPU (a bundle for a fleet with AVX2-only machines); 8bit: only for VNNI/AMX machines.
INT8_WEIGHTS = ("auto", "7bit", "8bit")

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


def int8_reduce_range(int8_weights: str) -> bool:
    """--int8-weights -> onnxruntime's reduce_range (7-bit weights) for the int8 driving graph made here.

    8bit is refused on a CPU whose kernels saturate 8-bit weights: the graph's gates run here, and
    would measure saturated outputs, not the graph's own."""
    if int8_weights not in INT8_WEIGHTS:
        raise PrecisionError(f"unknown int8 weights {int8_weights!r}: expected one of {', '.join(INT8_WEIGHTS)}")
    here = cpu_int8_support()
    if int8_weights == "8bit" and saturates_8bit_weights(here):
        raise PrecisionError(
            f"int8 weights 8bit: this CPU's int8 path is {here['int8_fast_path']}, whose onnxruntime kernels "
            f"saturate 8-bit weights, so such a graph can be neither gated nor run here; expected 7bit or auto "
            f"here, or derive 8bit on a CPU with VNNI or AMX")
    return {"auto": saturates_8bit_weights(here), "7bit": True, "8bit": False}[int8_weights]
