"""Exact rewrites of an fp32 graph into the spellings onnxruntime runs fastest, applied before a
precision pass quantizes it (each in place; each returns how many sites it rewrote).

    reciprocal_sqrt_as_div   x * (1 / sqrt(v)) -> x / sqrt(v): what SimplifiedLayerNormFusion
                             matches, so an RMSNorm runs as one kernel instead of seven passes

Every rewrite is exact up to float rounding; the precision gates measure the result against the
graph as exported.
"""

from __future__ import annotations

import onnx


def reciprocal_sqrt_as_div(model: onnx.ModelProto) -> int:
    """Rewrite Mul(x, Reciprocal(Sqrt(v))) as Div(x, Sqrt(v)) in place; -> how many."""
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    producer = {out: node for node in model.graph.node for out in node.output}
    dropped = []
    for node in model.graph.node:
        if node.op_type != "Reciprocal" or getattr(producer.get(node.input[0]), "op_type", None) != "Sqrt":
            continue
        readers = consumers.get(node.output[0], [])
        if len(readers) != 1 or readers[0].op_type != "Mul" or list(readers[0].input).count(node.output[0]) != 1:
            continue
        mul = readers[0]
        x = mul.input[1] if mul.input[0] == node.output[0] else mul.input[0]
        mul.op_type = "Div"
        del mul.input[:]
        mul.input.extend([x, node.input[0]])
        dropped.append(node)
    for node in dropped:
        model.graph.node.remove(node)
    return len(dropped)
