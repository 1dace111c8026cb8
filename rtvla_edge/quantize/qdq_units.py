"""The int8 driving pass's graph editing: the all-int8 graph's quantized nodes ("units": a node with
its QuantizeLinear/DequantizeLinear inputs) put into the fp32 graph one by one, and the bias Add
folded into the integer MatMul. Pure onnx.ModelProto -> onnx.ModelProto; `driving.py` decides which
units go in."""

from __future__ import annotations

import onnx

# Not Conv: the one Conv is the patch embedding (~1% of the MACs), and onnxruntime's QLinearConv
# needs a quantized output, which its reader (a Reshape into the fp32 token stream) would
# dequantize at once; with an fp32 output it ran as DequantizeLinear + fp32 Conv, no gain.
QUANTIZED_OP_TYPES = ("MatMul", "Gemm")


def quantized_nodes(int8: onnx.ModelProto) -> list[str]:
    """Names of the nodes the quantizer turned int8: those reading a DequantizeLinear output."""
    dequantized = {n.output[0] for n in int8.graph.node if n.op_type == "DequantizeLinear"}
    return [n.name for n in int8.graph.node
            if n.op_type in QUANTIZED_OP_TYPES and any(i in dequantized for i in n.input)]


def quantized_only(fp32: onnx.ModelProto, int8: onnx.ModelProto, names: set[str]) -> onnx.ModelProto:
    """The fp32 graph with exactly the nodes `names` as the all-int8 graph has them.

    A quantized node's unit is its QuantizeLinear -> DequantizeLinear inputs (activations) and
    DequantizeLinear inputs (weights, biases). The quantizer keeps node names and nearly all tensor
    names, so a unit drops into the fp32 graph in place of its node; an activation's Q/DQ pair
    shared by several quantized readers (q, k, v of one norm output) is inserted once and shared.
    The exception is a graph output that is also read by a quantized node (`visual_tokens`): the
    quantizer gives the DequantizeLinear its name and renames the producer's output, so that pair
    is renamed back here.
    """
    fp32_tensors = ({i.name for i in fp32.graph.input} | {t.name for t in fp32.graph.initializer}
                    | {out for node in fp32.graph.node for out in node.output})
    fp32_nodes = {node.name: node for node in fp32.graph.node}
    producer = {out: node for node in int8.graph.node for out in node.output}
    int8_nodes = {node.name: node for node in int8.graph.node}

    def fp32_name(tensor: str) -> str:
        """The fp32 graph's name for an int8-graph tensor (renamed producer outputs mapped back)."""
        if tensor in fp32_tensors:
            return tensor
        made_by = producer[tensor]
        return fp32_nodes[made_by.name].output[list(made_by.output).index(tensor)]

    nodes, inserted = [], {}  # inserted: int8-graph DequantizeLinear output -> name used here
    for node in fp32.graph.node:
        if node.name not in names:
            nodes.append(node)
            continue
        unit = onnx.NodeProto()
        unit.CopyFrom(int8_nodes[node.name])
        for index, tensor in enumerate(unit.input):
            dequantize = producer.get(tensor)
            if dequantize is None or dequantize.op_type != "DequantizeLinear":
                continue
            if tensor not in inserted:
                inserted[tensor] = tensor if tensor not in fp32_tensors else f"{tensor}_int8_dequantized"
                quantize = producer.get(dequantize.input[0])
                if quantize is not None and quantize.op_type == "QuantizeLinear":
                    nodes.append(_renamed(quantize, {quantize.input[0]: fp32_name(quantize.input[0])}))
                nodes.append(_renamed(dequantize, {tensor: inserted[tensor]}))
            unit.input[index] = inserted[tensor]
        nodes.append(unit)
    used = {name for node in nodes for name in node.input} | {o.name for o in fp32.graph.output}
    model = onnx.ModelProto()
    model.CopyFrom(fp32)  # the caller's graph stays intact (cheap where initializers reference files, as the pass's do)
    for field in (model.graph.node, model.graph.initializer, model.graph.value_info):
        del field[:]
    del model.opset_import[:]
    model.opset_import.extend(int8.opset_import)  # per-channel DequantizeLinear needs the int8 graph's opsets
    model.graph.node.extend(nodes)
    present = set()
    for initializers in (fp32.graph.initializer, int8.graph.initializer):
        for tensor in initializers:
            if tensor.name in used and tensor.name not in present:
                model.graph.initializer.append(tensor)
                present.add(tensor.name)
    return model


def fuse_bias_into_integer_matmul(model: onnx.ModelProto) -> int:
    """Rewrite DequantizeLinear(x_q), DequantizeLinear(w_q) -> MatMul -> Add(bias) as one
    com.microsoft MatMulIntegerToFloat(x_q, w_q, scales, zero points, bias), in place; -> how many.

    onnxruntime makes a MatMulIntegerToFloat of the QDQ MatMul by itself when it loads the graph,
    but leaves the bias Add as a separate pass over every output (55 of them in rtvla-small);
    the op's own bias input adds it while the output is still in registers.
    """
    from onnx import helper

    producer = {out: node for node in model.graph.node for out in node.output}
    readers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    initializers = {t.name: t for t in model.graph.initializer}
    outputs = {o.name for o in model.graph.output}

    def made_by(name, op_type):
        node = producer.get(name)
        return node if node is not None and node.op_type == op_type else None

    replace = {}
    for matmul in model.graph.node:
        if matmul.op_type != "MatMul" or matmul.output[0] in outputs or len(readers.get(matmul.output[0], [])) != 1:
            continue
        x, w, add = made_by(matmul.input[0], "DequantizeLinear"), made_by(matmul.input[1], "DequantizeLinear"), \
            readers[matmul.output[0]][0]
        if x is None or w is None or w.input[0] not in initializers or add.op_type != "Add":
            continue
        bias = add.input[1] if add.input[0] == matmul.output[0] else add.input[0]
        columns = initializers[w.input[0]].dims[-1]
        if bias not in initializers or list(initializers[bias].dims) != [columns] \
                or initializers[bias].data_type != onnx.TensorProto.FLOAT:
            continue
        fused = helper.make_node(
            "MatMulIntegerToFloat", [x.input[0], w.input[0], x.input[1], w.input[1], x.input[2], w.input[2], bias],
            [add.output[0]], name=f"{matmul.name}/with_bias", domain="com.microsoft")
        replace[matmul.name], replace[add.name] = fused, None
    if not replace:
        return 0
    nodes = [replace.get(n.name, n) if n.name in replace else n for n in model.graph.node]
    del model.graph.node[:]
    model.graph.node.extend(_live(nodes, outputs))
    used = {name for node in model.graph.node for name in node.input}
    live_initializers = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(live_initializers)
    if not any(o.domain == "com.microsoft" for o in model.opset_import):
        model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    return sum(node is not None for node in replace.values())


def _live(nodes: list, outputs: set[str]) -> list[onnx.NodeProto]:
    """`nodes` without the Nones and without nodes whose outputs nothing reads any more."""
    nodes = [n for n in nodes if n is not None]
    while True:
        used = {name for node in nodes for name in node.input} | outputs
        kept = [n for n in nodes if any(o in used for o in n.output)]
        if len(kept) == len(nodes):
            return kept
        nodes = kept


def _renamed(node: onnx.NodeProto, names: dict[str, str]) -> onnx.NodeProto:
    """A copy of `node` with the tensors in `names` (inputs or outputs) renamed."""
    copy = onnx.NodeProto()
    copy.CopyFrom(node)
    for field in (copy.input, copy.output):
        for i, tensor in enumerate(field):
            field[i] = names.get(tensor, tensor)
    return copy
