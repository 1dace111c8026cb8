"""Two facts about onnxruntime's CPU integer kernels that set the int8/int4 recipes per CPU.

    python benchmarks/int8_kernels.py [--threads 2] [--repeats 300] [--json]

1. Exactness of U8S8 (the int8 driving graph's MatMulIntegerToFloat, here a bare MatMulInteger):
   random uint8 x int8 operands, (8, 256) x (256, 64), with 8-bit weights (-128..127) and 7-bit
   ones (-64..63), and the worst case (all 255 x all 127 / 63), against the exact int64 product.
   Where the CPU has no VNNI/AMX, MLAS sums pairs of products in a saturating int16 (vpmaddubsw).
2. Speed of one-row MatMulNBits (the decode step's kernel, accuracy_level 4) with and without zero
   points, at rtvla-small's decoder shapes, 4 and 8 bits: the two forms interleaved, medians.
The CPU's int8 path (runtime/cpu.py) and the machine's load are printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from _stamp import format_stamp, stamp
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.quantize.language import quantize_weights
from rtvla_edge.runtime.cpu import cpu_int8_support, saturates_8bit_weights

DECODE_SHAPES = ((512, 768), (512, 2816), (1408, 512), (512, 151655))  # qkv, gate+up, down, LM head


def _session(model, threads: int) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # the two forms take turns
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def u8s8_errors(threads: int) -> dict:
    m, k, n = 8, 256, 64
    graph = helper.make_graph([helper.make_node("MatMulInteger", ["a", "b"], ["y"])], "u8s8",
                              [helper.make_tensor_value_info("a", TensorProto.UINT8, [m, k]),
                               helper.make_tensor_value_info("b", TensorProto.INT8, [k, n])],
                              [helper.make_tensor_value_info("y", TensorProto.INT32, [m, n])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    session, rng, found = _session(model, threads), np.random.default_rng(0), {}
    for name, high in (("8-bit weights", 128), ("7-bit weights", 64)):
        for case in ("random", "worst case"):
            if case == "random":
                a = rng.integers(0, 256, (m, k), dtype=np.uint8)
                b = rng.integers(-high, high, (k, n), dtype=np.int8)
            else:
                a, b = np.full((m, k), 255, np.uint8), np.full((k, n), high - 1, np.int8)
            exact = a.astype(np.int64) @ b.astype(np.int64)
            error = np.abs(exact - session.run(None, {"a": a, "b": b})[0])
            found[f"{name}, {case}"] = {"max_abs_error": int(error.max()),
                                        "of_largest_output": float(error.max() / np.abs(exact).max())}
    return found


def zero_point_speeds(threads: int, repeats: int) -> list[dict]:
    rng, rows = np.random.default_rng(0), []
    for bits in (4, 8):
        for k, n in DECODE_SHAPES:
            weights = rng.standard_normal((k, n)).astype(np.float32)
            sessions = {}
            for symmetric in (True, False):
                graph = helper.make_graph(
                    [helper.make_node("MatMul", ["x", "w"], ["y"], name="matmul")], "nbits",
                    [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, k])],
                    [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, n])],
                    initializer=[numpy_helper.from_array(weights, "w")])
                model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
                model.ir_version = 9
                quantize_weights(model, bits, symmetric=symmetric, pack_siblings=False)
                sessions[symmetric] = _session(model, threads)
            x = rng.standard_normal((1, 1, k)).astype(np.float32)
            times = {True: [], False: []}
            for session in sessions.values():
                for _ in range(20):
                    session.run(None, {"x": x})
            for _ in range(repeats if n < 10_000 else max(repeats // 8, 10)):
                for symmetric, session in sessions.items():
                    start = time.perf_counter()
                    session.run(None, {"x": x})
                    times[symmetric].append((time.perf_counter() - start) * 1e3)
            symmetric_ms, zero_points_ms = float(np.median(times[True])), float(np.median(times[False]))
            rows.append({"bits": bits, "k": k, "n": n, "symmetric_ms": symmetric_ms, "zero_points_ms": zero_points_ms,
                         "zero_points_over_symmetric": zero_points_ms / symmetric_ms})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    cpu = cpu_int8_support()
    contention = CpuContention().start()
    errors, speeds = u8s8_errors(args.threads), zero_point_speeds(args.threads, args.repeats)
    record = {"stamp": stamp(threads=args.threads, providers=["CPUExecutionProvider"], precision="int8/int4",
                             cpu_int8=cpu, machine_load=contention.stop()),
              "u8s8_errors": errors, "zero_points": speeds}
    if args.json:
        print(json.dumps(record, indent=2))
        return
    load = record["stamp"]["machine_load"]["others_cpu_share"]
    print(format_stamp(record["stamp"]))
    print(f"int8 path: {cpu['int8_fast_path']}; 8-bit weights saturate here: {saturates_8bit_weights(cpu)}"
          + (f"; other processes' CPU share {load:.1%}" if load is not None else ""))
    print("U8S8 MatMulInteger (8 x 256) x (256 x 64) against the exact product:")
    for name, e in errors.items():
        print(f"  {name:28s} max |error| {e['max_abs_error']:>9,}  = {e['of_largest_output']:.2%} of the largest output")
    print(f"one-row MatMulNBits, accuracy_level 4, {args.threads} threads, medians (ms):")
    for r in speeds:
        print(f"  {r['bits']}-bit {r['k']:>5} x {r['n']:<7} symmetric {r['symmetric_ms']:.3f}  zero points "
              f"{r['zero_points_ms']:.3f}  ({r['zero_points_over_symmetric']:.2f}x)")


if __name__ == "__main__":
    main()
