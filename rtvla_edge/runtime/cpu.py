"""What this x86 CPU offers the kernels onnxruntime dispatches on, read from /proc/cpuinfo.

Which int8 GEMM onnxruntime's MLAS runs depends on the CPU, and so does its exactness:

    amx    AMX-INT8 tiles (Sapphire Rapids and later): the fastest path, int32 accumulation
    vnni   AVX-512 VNNI or AVX-VNNI 8-bit dot products: int32 accumulation
    avx2   no 8-bit dot product: u8 x s8 pairs are summed by vpmaddubsw into a SATURATING int16,
           so 8-bit weights overflow it (255 * 127 * 2 > 32767). Measured on this project's AMD EPYC
           (Zen 3, AVX2 only): a U8S8 MatMulInteger over random uint8 x int8 operands was off by 12% of
           its largest output; with weights in 7 bits (-64..63) it was exact (benchmarks/int8_kernels.py).
    none   no int8 fast path

Torch- and onnx-free: the runtime checks a bundle's int8 recipe against it before running it.
"""

from __future__ import annotations

from functools import lru_cache

from rtvla_edge.core.errors import PrecisionError

FEATURES = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8", "amx_bf16")


def cpu_int8_support(flags: set[str] | None = None) -> dict:
    """{feature: present} for FEATURES, and `int8_fast_path`: amx, vnni, avx2 or none (see above)."""
    if flags is None:
        flags = cpu_flags()
    support = {name: name in flags for name in FEATURES}
    if support["amx_int8"]:
        path = "amx"
    elif support["avx512_vnni"] or support["avx_vnni"]:
        path = "vnni"
    elif support["avx2"]:
        path = "avx2"
    else:
        path = "none"
    support["int8_fast_path"] = path
    return support


def saturates_8bit_weights(cpu: dict) -> bool:
    """Whether this CPU's U8S8 kernels can overflow with 8-bit weights, so int8 weights must keep to
    7 bits (onnxruntime's reduce_range; its own advice for non-VNNI machines). VNNI and AMX
    accumulate in int32 and need no such headroom."""
    return cpu["int8_fast_path"] in ("avx2", "none")


def feature_summary(flags: set[str] | None = None) -> str:
    """The features present, for a benchmark's stamp: 'avx2, avx512f, ...' or 'none'."""
    support = cpu_int8_support(flags)
    return ", ".join(name for name in FEATURES if support[name]) or "none"


@lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def check_int8_weights_fit(name: str, entry: dict, root) -> None:
    """Refuse graph `name` (its manifest entry) where it holds U8S8 int8 with 8-bit weights and this
    CPU's int8 kernels saturate them: its outputs would be wrong, not slow (PrecisionError).

    Only the static QDQ driving graph multiplies u8 activations by s8 weights; the MatMulNBits
    decoder quantizes activations to s8 and multiplies magnitudes, which stays within int16 (measured
    exact to its activation rounding on the AVX2 EPYC). A recipe without `reduce_range` predates
    it and was made with onnxruntime's default, 8-bit weights.
    """
    recipe = entry.get("recipe") or {}
    if entry.get("precision") != "int8" or not str(recipe.get("format", "")).startswith("QDQ"):
        return
    if recipe.get("reduce_range", False):
        return
    here = cpu_int8_support()
    if not saturates_8bit_weights(here):
        return
    made_on = (recipe.get("cpu") or {}).get("int8_fast_path", "unknown")
    raise PrecisionError(
        f"bundle {root}: graph {name!r} is int8 with 8-bit weights (quantized where the int8 path is {made_on}), "
        f"but this CPU's int8 path is {here['int8_fast_path']}: its onnxruntime kernels sum u8 x s8 pairs in a "
        f"saturating int16 that 8-bit weights overflow, so the graph's outputs would be wrong; expected a graph "
        f"with 7-bit weights here (rtvla-edge quantize FP32_BUNDLE -o OUT --precision int8 --int8-weights 7bit "
        f"--ckpt CKPT, on any CPU)")
