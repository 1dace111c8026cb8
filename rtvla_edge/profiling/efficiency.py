"""How close a graph comes to the machine's limits, from its measured latency.

    compute-bound (the driving graphs):   GFLOPs per frame / latency  ->  / measured GEMM GFLOP/s
    memory-bound (one decode step):       weight bytes per step / latency  ->  / measured read GB/s

GFLOPs per frame come from `rtvla_edge.models.stats` (matmul-like ops at 2*M*N*K, counted on the meta
device; needs torch). Weight bytes per decode step come from the decoder graph itself: every
initializer is read once per step, except embedding tables consumed only by a Gather, which read
one row per token (an untied teacher's input embedding). The KV cache read is left out: at the
lengths profiled it is well under 2% of the weights.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from rtvla_edge.profiling.machine import Limits


def driving_gflops(model_config: dict) -> float | None:
    """GFLOPs of one driving frame at batch 1 for a manifest's model config; None without torch."""
    if importlib.util.find_spec("torch") is None:
        return None
    from rtvla_edge.core.config import from_dict
    from rtvla_edge.models.stats import model_stats

    return model_stats(from_dict(model_config))["driving"]


def weight_bytes_per_step(onnx_path: str | Path) -> int | None:
    """Bytes of initializers a decode step reads; None without the `onnx` package."""
    try:
        import onnx
        from onnx.helper import tensor_dtype_to_np_dtype
    except ModuleNotFoundError:
        return None
    graph = onnx.load(str(onnx_path), load_external_data=False).graph
    consumers: dict[str, set[tuple[str, int]]] = {}
    for node in graph.node:
        for position, name in enumerate(node.input):
            consumers.setdefault(name, set()).add((node.op_type, position))
    total = 0
    for tensor in graph.initializer:
        if consumers.get(tensor.name) == {("Gather", 0)}:
            continue  # an embedding table: one row per token
        count = 1
        for dim in tensor.dims:
            count *= dim
        total += count * tensor_dtype_to_np_dtype(tensor.data_type).itemsize
    return total


def compute_bound(gflops: float | None, latency_ms: float, cpu_ms: float | None, limits: Limits) -> dict:
    """`cpu_ms`: the process CPU time of the same calls (all threads), for the per-CPU-second
    fraction; None when workers spin, since spinning is CPU time that does no work."""
    if gflops is None:
        return {"gflops_per_frame": None, "latency_ms": latency_ms, "note": "GFLOPs need torch (rtvla_edge.models.stats)"}
    achieved = gflops / (latency_ms / 1e3)
    per_cpu_s = gflops / (cpu_ms / 1e3) if cpu_ms else None
    return {
        "gflops_per_frame": gflops,
        "latency_ms": latency_ms,
        "achieved_gflops": achieved,
        "fraction_of_gemm_numpy": achieved / limits.gemm_gflops_numpy,
        "fraction_of_gemm_onnxruntime": achieved / limits.gemm_gflops_ort if limits.gemm_gflops_ort else None,
        "fraction_of_gemm_peak": achieved / limits.gemm_gflops_peak,
        "cpu_ms": cpu_ms,
        "achieved_gflops_per_cpu_s": per_cpu_s,
        "fraction_of_gemm_peak_per_cpu_s": per_cpu_s / limits.gemm_gflops_per_cpu_s_peak if per_cpu_s else None,
    }


def memory_bound(weight_bytes: int | None, latency_ms: float, limits: Limits) -> dict:
    if weight_bytes is None:
        return {"weight_bytes_per_step": None, "latency_ms": latency_ms, "note": "weight bytes need the onnx package"}
    achieved = weight_bytes / (latency_ms / 1e3) / 1e9
    result = {
        "weight_bytes_per_step": weight_bytes,
        "latency_ms": latency_ms,
        "achieved_gbs": achieved,
        "fraction_of_bandwidth": achieved / limits.bandwidth_gbs,
    }
    if result["fraction_of_bandwidth"] > 1:
        result["note"] = (f"faster than the measured memory read bandwidth: its {weight_bytes / 1e6:.1f} MB of weights "
                          f"are served from the CPU caches, so this fraction is not a DRAM figure")
    return result


def of_modes(timings: dict, graphs: dict, limits: Limits, spinning: bool) -> dict:
    """Fractions of `limits` for every graph whose mode was measured (p50 latencies).

    The student's driving graph is judged on the graph run alone (`inference_ms`), like the eager
    baseline; the teacher's vision-only frame on its whole pass (preprocessing and heads are
    milliseconds against seconds). Decode steps are the steps after the prefill. CPU time is per
    whole call (a step's preprocessing included: about 1% of the student's driving frame), and
    used only when the target's workers sleep (`spinning` False): a spinning worker's CPU time
    is waiting, not work. Never for PyTorch eager, whose OpenMP workers spin at every barrier.
    """
    out = {}
    student, teacher = graphs["student"], graphs.get("teacher")
    pairs = [
        ("student_driving_graph", "student_vision", "inference_ms", student, "compute"),
        ("student_driving_eager", "student_eager", None, student, "compute"),
        ("student_decode_step", "student_vision_language", "token_ms", student, "memory"),
        ("teacher_vision_frame", "teacher_vision", None, teacher, "compute"),
        ("teacher_decode_step", "teacher_kv", "token_ms", teacher, "memory"),
    ]
    for name, mode, part, costs, bound in pairs:
        timing = timings.get(mode)
        stats = timing and (timing.part(part) if part else timing.stats)
        if not stats:
            continue
        cpu_ms = None if spinning or mode == "student_eager" or not timing.cpu else timing.cpu.p50_ms
        out[name] = (compute_bound(costs["driving_gflops"], stats.p50_ms, cpu_ms, limits)
                     if bound == "compute" else memory_bound(costs["decode_weight_bytes"], stats.p50_ms, limits))
    return out
