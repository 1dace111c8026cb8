"""Is there a faster fp32 attention on onnxruntime's CPU provider than the plain ops the driving graph
is exported as? The question behind issue 11's driving int8 goal: the attention products stay fp32,
and in the int8 graph they are ~40% of a frame.

    python benchmarks/attention_kernels.py [--threads 2] [--repeats 15] [--rounds 3] [--json]

rtvla-small's two attention shapes, batch 1, fp32, same random q/k/v for every form:
    encoder (EVA-02-S):  513 tokens, 6 heads of 64, no mask
    driving LM:          553 tokens, 8 heads of 64, causal
Forms, each one graph, timed round by round (medians):
    plain ops         Reshape/Transpose, MatMul, Mul, [Add mask], Softmax, MatMul, Transpose/Reshape:
                      what the exported graph holds (onnxruntime then fuses the scale and transposes)
    MultiHeadAttention  com.microsoft, q/k/v (1, S, H*D); causal via unidirectional=1
    GroupQueryAttention com.microsoft, causal only (as it always is), kv_num_heads = heads, no past
Every form's output is checked against the plain ops' (max abs difference printed).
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

SHAPES = (("encoder", 513, 6, False), ("driving LM", 553, 8, True))
HEAD_DIM = 64
MS = "com.microsoft"


def session(nodes, inputs, initializers, threads: int) -> ort.InferenceSession:
    width = inputs[0].type.tensor_type.shape.dim[2].dim_value
    seq = inputs[0].type.tensor_type.shape.dim[1].dim_value
    output = helper.make_tensor_value_info("o", TensorProto.FLOAT, [1, seq, width])
    graph = helper.make_graph(nodes, "attention", inputs, [output], list(initializers))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18), helper.make_opsetid(MS, 1)])
    model.ir_version = 9
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.set_denormal_as_zero", "1")  # as the runtime opens sessions
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def plain_ops(seq: int, heads: int, causal: bool) -> tuple[list, list]:
    inits = [numpy_helper.from_array(np.array([1, seq, heads, HEAD_DIM], np.int64), "split_heads"),
             numpy_helper.from_array(np.array([1, seq, heads * HEAD_DIM], np.int64), "merge_heads"),
             numpy_helper.from_array(np.array(HEAD_DIM ** -0.5, np.float32), "scale")]
    nodes = []
    for name in "qkv":
        nodes += [helper.make_node("Reshape", [name, "split_heads"], [name + "4"]),
                  helper.make_node("Transpose", [name + "4"], [name + "t"], perm=[0, 2, 1, 3])]
    nodes += [helper.make_node("Transpose", ["kt"], ["ktt"], perm=[0, 1, 3, 2]),
              helper.make_node("MatMul", ["qt", "ktt"], ["scores"]),
              helper.make_node("Mul", ["scores", "scale"], ["scaled"])]
    logits = "scaled"
    if causal:  # as models/layers.causal_mask: finfo.min above the diagonal
        mask = np.where(np.triu(np.ones((seq, seq), bool), 1), np.finfo(np.float32).min, 0).astype(np.float32)
        inits.append(numpy_helper.from_array(mask[None, None], "mask"))
        nodes.append(helper.make_node("Add", ["scaled", "mask"], ["masked"]))
        logits = "masked"
    nodes += [helper.make_node("Softmax", [logits], ["weights"], axis=-1),
              helper.make_node("MatMul", ["weights", "vt"], ["context"]),
              helper.make_node("Transpose", ["context"], ["context_t"], perm=[0, 2, 1, 3]),
              helper.make_node("Reshape", ["context_t", "merge_heads"], ["o"])]
    return nodes, inits


def forms(seq: int, heads: int, causal: bool) -> dict[str, tuple[list, list]]:
    found = {"plain ops": plain_ops(seq, heads, causal),
             "MultiHeadAttention": ([helper.make_node("MultiHeadAttention", ["q", "k", "v"], ["o"], domain=MS,
                                                      num_heads=heads, unidirectional=int(causal),
                                                      scale=HEAD_DIM ** -0.5)], [])}
    if causal:
        lengths = [numpy_helper.from_array(np.array([seq - 1], np.int32), "seqlens_k"),
                   numpy_helper.from_array(np.array(seq, np.int32), "total_length")]
        found["GroupQueryAttention"] = ([helper.make_node(
            "GroupQueryAttention", ["q", "k", "v", "", "", "seqlens_k", "total_length"], ["o", "present_k", "present_v"],
            domain=MS, num_heads=heads, kv_num_heads=heads, scale=HEAD_DIM ** -0.5)], lengths)
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=15, help="timed runs per form per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    contention = CpuContention().start()
    rng = np.random.default_rng(0)
    results = []
    for label, seq, heads, causal in SHAPES:
        width = heads * HEAD_DIM
        feed = {name: rng.standard_normal((1, seq, width)).astype(np.float32) for name in "qkv"}
        inputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, seq, width]) for name in "qkv"]
        sessions = {name: session(nodes, inputs, inits, args.threads) for name, (nodes, inits) in forms(seq, heads, causal).items()}
        samples = {name: [] for name in sessions}
        outputs = {}
        for _ in range(args.rounds):
            for name, s in sessions.items():
                s.run(None, feed)  # warm-up of this round
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    outputs[name] = s.run(["o"], feed)[0]
                    samples[name].append((time.perf_counter() - t0) * 1e3)
        reference = outputs["plain ops"]
        results.append({"shape": label, "tokens": seq, "heads": heads, "causal": causal, "forms": {
            name: {"p50_ms": float(np.median(t)), "max_abs_diff_vs_plain": float(np.abs(outputs[name] - reference).max())}
            for name, t in samples.items()}})
    record = {"stamp": stamp(threads=args.threads, providers=["CPUExecutionProvider"],
                             machine_load=contention.stop()), "results": results}
    if args.json:
        print(json.dumps(record, indent=2))
        return
    print(format_stamp(record["stamp"]))
    print(f"other processes' CPU share {record['stamp']['machine_load']['others_cpu_share']:.3f}; "
          f"{args.rounds} rounds x {args.repeats} runs per form, medians")
    for r in results:
        plain = r["forms"]["plain ops"]["p50_ms"]
        print(f"{r['shape']}: {r['tokens']} tokens, {r['heads']} heads of {HEAD_DIM}, {'causal' if r['causal'] else 'no mask'}")
        for name, f in r["forms"].items():
            print(f"  {name:<20} {f['p50_ms']:7.2f} ms  {plain / f['p50_ms']:.2f}x plain ops  "
                  f"max |diff| {f['max_abs_diff_vs_plain']:.1e}")


if __name__ == "__main__":
    main()
