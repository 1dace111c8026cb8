"""Exact rewrites of an fp32 graph into the spellings onnxruntime runs fastest, applied before a
precision pass quantizes it (each in place; each returns how many sites it rewrote).

    reciprocal_sqrt_as_div   x * (1 / sqrt(v)) -> x / sqrt(v): what SimplifiedLayerNormFusion
                             matches, so an RMSNorm runs as one kernel instead of seven passes
    unpack_split_matmuls     MatMul(x, W) [+ b] -> Split(last axis) -> one MatMul [+ b] per part:
                             no Split copying the product apart (EVA-02's packed SwiGLU fc1)
    drop_unused_initializers the cleanup after a rewrite (these, and the decoder passes')

Every rewrite is exact up to float rounding; the precision gates measure the result against the
graph as exported.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper


def reciprocal_sqrt_as_div(model: onnx.ModelProto) -> int:
    """Rewrite Mul(x, Reciprocal(Sqrt(v))) as Div(x, Sqrt(v)) in place; -> how many."""
    producer, consumers = _wiring(model)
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


def unpack_split_matmuls(model: onnx.ModelProto) -> int:
    """Rewrite MatMul(x, W) [-> Add(b)] -> Split(last axis) as one MatMul(x, W[:, part]) [-> Add(b[part])]
    per output of the Split, in place; -> how many Splits went away.

    Why: the Split copies the whole product apart again (EVA-02-S's fused SwiGLU fc1: 513 x 2048
    floats per block, 12 blocks; 4.7 ms of Splits in an int8 frame, `rtvla-edge profile --trace`).
    The parts are the same dot products over the same K, and an int8 pass quantizes W per output
    column, so each part's int8 weights and scales are exactly the packed ones'; both MatMuls read
    one quantized x. Only a Split along the product's last axis, fed by nothing else, is rewritten.
    """
    inits = {t.name: t for t in model.graph.initializer}
    ranks = _ranks(model)
    producer, consumers = _wiring(model)
    rewritten = 0
    for split in [n for n in model.graph.node if n.op_type == "Split"]:
        found = _matmul_before(split, producer, consumers, inits)
        rank = ranks.get(split.input[0])
        axis = next((helper.get_attribute_value(a) for a in split.attribute if a.name == "axis"), 0)
        if found is None or rank is None or axis not in (-1, rank - 1):
            continue
        matmul, add, bias_name = found
        weight = numpy_helper.to_array(inits[matmul.input[1]])
        sizes = _split_sizes(split, inits, weight.shape[1])
        if sizes is None:
            continue
        bias = None if bias_name is None else numpy_helper.to_array(inits[bias_name])
        parts, start = [], 0
        for j, (size, output) in enumerate(zip(sizes, split.output)):
            name = f"{matmul.name}_part{j}"
            columns = slice(start, start + size)
            model.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(weight[:, columns]), name + ".weight"))
            product = output if bias is None else name + ".out"
            parts.append(helper.make_node("MatMul", [matmul.input[0], name + ".weight"], [product], name=name))
            if bias is not None:
                model.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(bias[columns]), name + ".bias"))
                parts.append(helper.make_node("Add", [product, name + ".bias"], [output], name=name + "_bias"))
            start += size
        at = list(model.graph.node).index(matmul)
        for node in [n for n in (matmul, add, split) if n is not None]:
            model.graph.node.remove(node)
        for offset, node in enumerate(parts):
            model.graph.node.insert(at + offset, node)
        rewritten += 1
    drop_unused_initializers(model)
    return rewritten


def drop_unused_initializers(model: onnx.ModelProto) -> None:
    """Initializers no node reads and no graph output names, removed (after a rewrite replaced them)."""
    used = {name for node in model.graph.node for name in node.input}
    used |= {output.name for output in model.graph.output}
    keep = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)


def _wiring(model: onnx.ModelProto) -> tuple[dict[str, onnx.NodeProto], dict[str, list[onnx.NodeProto]]]:
    """(the node producing each value, the nodes reading each value)."""
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    return {out: node for node in model.graph.node for out in node.output}, consumers


def _matmul_before(split, producer, consumers, inits):
    """(MatMul, bias Add or None, bias initializer or None) feeding `split` alone, with a constant 2-D
    weight; None for any other shape of graph."""
    node = producer.get(split.input[0])
    add = bias = None
    if node is not None and node.op_type == "Add":
        constant = [i for i in node.input if i in inits and len(inits[i].dims) == 1]
        if len(constant) != 1 or len(consumers.get(node.output[0], [])) != 1:
            return None
        add, bias = node, constant[0]
        node = producer.get(next(i for i in node.input if i != bias))
    if node is None or node.op_type != "MatMul" or node.input[1] not in inits or len(inits[node.input[1]].dims) != 2:
        return None
    if len(consumers.get(node.output[0], [])) != 1:
        return None
    return node, add, bias


def _split_sizes(split, inits, columns: int) -> list[int] | None:
    if len(split.input) > 1 and split.input[1]:
        if split.input[1] not in inits:
            return None
        sizes = [int(v) for v in numpy_helper.to_array(inits[split.input[1]])]
    else:
        parts = next((helper.get_attribute_value(a) for a in split.attribute if a.name == "num_outputs"), len(split.output))
        if columns % parts:
            return None
        sizes = [columns // parts] * parts
    return sizes if sum(sizes) == columns and len(sizes) == len(split.output) else None


def _ranks(model: onnx.ModelProto) -> dict[str, int]:
    """Ranks of the graph's values, from onnx shape inference (the graph itself is not changed)."""
    inferred = onnx.shape_inference.infer_shapes(model)
    values = list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output)
    return {v.name: len(v.type.tensor_type.shape.dim) for v in values if v.type.tensor_type.HasField("shape")}
