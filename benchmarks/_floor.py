"""Decode floors from the read the decoder actually does: onnxruntime's own batch-1 weight kernels.

A greedy step at batch 1 reads every decoder weight once, through the same kernel per precision:
fp32 MatMul/Gemm with one row (MLAS GEMV), or MatMulNBits at 8 or 4 bits (accuracy_level 4, the
recipe's). `GemvProbe(kind)` times that kernel alone on a weight of 2x the last-level cache (256 MiB to
1 GiB, so every call streams it from memory) and reports bytes read per second; the step's floor is the
decoder's weight bytes at that precision over that rate.

Why not `np.max` over a big array (the previous floor): numpy's max is one thread of SIMD compares;
on this 2-core Xeon it read ~15 GB/s under load while onnxruntime's GEMV read 32.7 GB/s, so a floor
from it was twice too lenient and every "x over the floor" flattered the decoder.

The weights are random bytes (a kernel's read rate does not depend on the values), built directly
in their stored layout, so no 1 GiB fp32 source is quantized first.
"""

from __future__ import annotations

import time

import numpy as np

KINDS = ("fp32", "int8", "int4")


def last_level_cache_bytes() -> int | None:
    """The L3 size Linux reports (a VM may report the host's), or None."""
    try:
        text = open("/sys/devices/system/cpu/cpu0/cache/index3/size").read().strip()
    except OSError:
        return None
    scale = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(text[-1], 1)
    return int(text.rstrip("KMG")) * scale


def probe_bytes() -> int:
    """2x the last-level cache, between 256 MiB and 1 GiB: every call must stream from memory."""
    cache = last_level_cache_bytes() or (128 << 20)
    return int(min(max(2 * cache, 256 << 20), 1 << 30))


def probe_model(kind: str, k: int = 2048, nbytes: int | None = None):
    """(onnx model, weight bytes): y = x @ W with W of `nbytes` bytes in `kind`'s stored form."""
    from onnx import TensorProto, helper, numpy_helper

    nbytes = nbytes or probe_bytes()
    rng = np.random.default_rng(0)
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, k])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, None])
    if kind == "fp32":
        n = nbytes // (4 * k)
        w = numpy_helper.from_array(rng.standard_normal((k, n), np.float32) * 0.01, "w")
        node = helper.make_node("MatMul", ["x", "w"], ["y"])
        inits = [w]
    else:
        bits = {"int8": 8, "int4": 4}[kind]
        blocks, blob = k // 32, 32 * bits // 8
        n = nbytes // (blocks * blob)
        packed = numpy_helper.from_array(rng.integers(0, 256, (n, blocks, blob), dtype=np.uint8), "w")
        scales = numpy_helper.from_array((rng.random((n, blocks), np.float32) * 1e-3).astype(np.float32), "s")
        zero_points = numpy_helper.from_array(
            np.full((n, (blocks * bits + 7) // 8), 0x88 if bits == 4 else 128, np.uint8), "z")
        node = helper.make_node("MatMulNBits", ["x", "w", "s", "z"], ["y"], domain="com.microsoft",
                                K=k, N=n, bits=bits, block_size=32, accuracy_level=4)
        inits = [packed, scales, zero_points]
    graph = helper.make_graph([node], f"gemv_{kind}", [x], [y], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18), helper.make_opsetid("com.microsoft", 1)])
    weight_bytes = sum(np.prod(t.dims) * (4 if t.data_type == TensorProto.FLOAT else 1) for t in inits)
    return model, int(weight_bytes)


class GemvProbe:
    """Best read rate (bytes/s) of one kind's batch-1 weight kernel, probed whenever `probe()` is called."""

    def __init__(self, kind: str, threads: int):
        import onnxruntime as ort

        model, self.weight_bytes = probe_model(kind)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        self.session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
        self.x = np.random.default_rng(1).standard_normal((1, 2048)).astype(np.float32)
        self.kind = kind
        self.best = 0.0
        self.session.run(None, {"x": self.x})  # first run: allocations, prepacking

    def probe(self, repeats: int = 5) -> float:
        for _ in range(repeats):
            t0 = time.perf_counter()
            self.session.run(None, {"x": self.x})
            self.best = max(self.best, self.weight_bytes / (time.perf_counter() - t0))
        return self.best


def decoder_weight_bytes(decoder_path) -> int:
    """Bytes of every initializer of a decoder graph (inline or external), counted once."""
    import onnx

    model = onnx.load(str(decoder_path), load_external_data=False)
    total = 0
    for tensor in model.graph.initializer:
        external = {e.key: e.value for e in tensor.external_data}
        total += int(external["length"]) if "length" in external else len(tensor.raw_data)
    return total


def kind_of(manifest: dict) -> str:
    """The decoder's weight kind in a bundle manifest (fp16 decoders are read as fp32 here: no CPU floor)."""
    precision = manifest["graphs"]["decoder"].get("precision", "fp32")
    return precision if precision in KINDS else "fp32"
