"""fp16 graphs for GPU targets, with the numerically fragile ops kept fp32.

    graph (fp32) --onnxruntime.transformers.float16 (weights and activations to fp16, Casts at the
        boundaries of what stays fp32; graph inputs and outputs keep their dtypes)--> graph (fp16)

Kept fp32, because these are where fp16 breaks (onnxruntime's and TensorRT's most reported fp16
bugs: LayerNorm overflow, softmax and norm outputs that come out all zero or NaN):
- normalisations: LayerNormalization and its fused forms, and the RMSNorms the exporter writes op
  by op (x * 1/sqrt(mean(x^2) + eps) * w): mean(x^2) of activations in the hundreds overflows
  fp16's 65,504, and eps = 1e-6 is below its normal range;
- Softmax: exp of large logits;
- residual sums: the stream `x = x + f(x)` grows layer after layer, and adding a small update to
  a large fp16 value rounds the update away. A residual Add is found structurally: an Add of two
  computed tensors one of which also feeds a normalisation (pre-norm blocks read the stream twice:
  the norm and the next residual Add).

Kept nodes that feed each other exchange fp32 directly (`drop_cast_round_trips`): the converter
alone would round every kept node's output to fp16 and back, which is the overflow this module
exists to avoid. Graph inputs and outputs keep their dtypes, so runners, manifests and gates need
no change.
"""

from __future__ import annotations

import os
from pathlib import Path

import onnx

from rtvla_edge.core.errors import ExportError

NORM_OP_TYPES = ("LayerNormalization", "SimplifiedLayerNormalization", "SkipLayerNormalization",
                 "SkipSimplifiedLayerNormalization", "GroupNormalization", "RMSNormalization")
FP32_OP_TYPES = (*NORM_OP_TYPES, "Softmax")


def convert_fp16(fp32_model: Path, out_model: Path, *, keep_fp32_op_types=FP32_OP_TYPES) -> dict:
    """Write an fp16 copy of `fp32_model` to `out_model` (atomically) and return the recipe.

    Raises ExportError when the converted graph does not load in onnxruntime (nothing is written).
    """
    import onnxruntime as ort
    from onnxruntime.transformers.float16 import convert_float_to_float16

    fp32_model, out_model = Path(fp32_model), Path(out_model)
    model = onnx.load(fp32_model)
    norms = rms_norm_nodes(model)
    residuals = residual_adds(model, norms)
    kept_nodes = sorted(norms | residuals)
    converted = convert_float_to_float16(
        model, keep_io_types=True, op_block_list=list(keep_fp32_op_types), node_block_list=kept_nodes,
    )
    drop_stale_initializer_types(converted)
    if converted.ByteSize() >= 2**31:  # onnx's type inference cannot read it: say so instead of guessing
        raise ExportError(f"{fp32_model.name}: over 2 GB as one protobuf; the fp16 pass needs onnx type inference")
    round_trips = drop_cast_round_trips(converted)
    tmp = out_model.with_name(out_model.name + ".tmp")
    try:
        onnx.save(converted, tmp)
        try:
            ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            raise ExportError(f"{fp32_model.name}: the fp16 graph does not load in onnxruntime ({exc})") from None
        os.replace(tmp, out_model)
    finally:
        tmp.unlink(missing_ok=True)
    op_types = [n.op_type for n in model.graph.node]
    return {
        "precision": "fp16",
        "converter": "onnxruntime.transformers.float16.convert_float_to_float16 (keep_io_types)",
        "kept_fp32_op_types": sorted(set(keep_fp32_op_types) & set(op_types)),
        "kept_fp32_nodes": {"rms_norm": len(norms), "residual_add": len(residuals),
                            "by_op_type": sum(t in keep_fp32_op_types for t in op_types)},
        "io_dtypes": "unchanged (Casts inside the graph)",
        "cast_round_trips_removed": round_trips,
        "why": "fp16 overflows in norms (mean of squares), softmax and the residual stream",
    }


def rms_norm_nodes(model: onnx.ModelProto) -> set[str]:
    """Nodes of the RMSNorms the exporter spells out: Pow(x, 2) -> ReduceMean -> Add(eps) -> Sqrt ->
    Reciprocal|Div -> Mul(x, .) -> Mul(., weight). Each match is the whole chain or nothing."""
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)

    def only_reader(node, op_types):
        readers = consumers.get(node.output[0], [])
        return readers[0] if len(readers) == 1 and readers[0].op_type in op_types else None

    found = set()
    for node in model.graph.node:
        if node.op_type != "Pow":
            continue
        chain, current = [node], node
        for op_types in (("ReduceMean",), ("Add",), ("Sqrt",), ("Reciprocal", "Div")):
            current = current and only_reader(current, op_types)
            chain.append(current)
        if current is None:
            continue
        scale = only_reader(current, ("Mul",))
        if scale is None or node.input[0] not in scale.input:
            continue
        chain.append(scale)
        weight = only_reader(scale, ("Mul",))
        found.update(n.name for n in chain + ([weight] if weight is not None else []))
    return found


def residual_adds(model: onnx.ModelProto, rms_norms: set[str]) -> set[str]:
    """Adds of two computed tensors where one of them also feeds a normalisation."""
    computed = {out for node in model.graph.node for out in node.output}
    constants = {n.output[0] for n in model.graph.node if n.op_type == "Constant"}
    normalised = {node.input[0] for node in model.graph.node
                  if node.op_type in NORM_OP_TYPES or (node.op_type == "Pow" and node.name in rms_norms)}
    return {node.name for node in model.graph.node
            if node.op_type == "Add" and len(node.input) == 2
            and all(i in computed and i not in constants for i in node.input)
            and any(i in normalised for i in node.input)}


def drop_stale_initializer_types(model: onnx.ModelProto) -> None:
    """Remove value_info entries that give an initializer another dtype than the initializer has.

    The exporter stores identical constants once (the norms' all-ones weights, Pow's exponent 2,
    the eps), so one initializer can feed a node that stays fp32 and one that turns fp16. The
    converter keeps such a tensor fp32 (with a Cast for the fp16 reader) but still records it as
    fp16 in value_info, and shape inference then rejects the graph ("Inferred elem type differs
    from existing elem type"). An initializer carries its own type, so the entry is redundant.
    """
    dtypes = {t.name: t.data_type for t in model.graph.initializer}
    stale = [v for v in model.graph.value_info
             if v.name in dtypes and v.type.tensor_type.elem_type != dtypes[v.name]]
    for value in stale:
        model.graph.value_info.remove(value)


def drop_cast_round_trips(model: onnx.ModelProto) -> int:
    """Let fp32 nodes read each other's fp32 outputs directly; -> how many round trips were cut.

    The converter handles every kept node on its own: it casts the node's inputs to fp32 and its
    outputs back to fp16, so two adjacent kept nodes talk through Cast(fp16) -> Cast(fp32). Inside
    an RMSNorm that rounds x^2 to fp16 between Pow and ReduceMean, which overflows for |x| > 256
    (a trained SmolLM2's residual stream reaches 505: the norm came out inf/0 and every token was
    wrong), and it stores the fp32 residual stream in fp16 between the Adds. Here a Cast(fp32) of a
    Cast(fp16) of an fp32 tensor is replaced by that tensor; Casts nobody reads then are dropped.
    """
    producer = {out: node for node in model.graph.node for out in node.output}
    to = {node.name: next(a.i for a in node.attribute if a.name == "to")
          for node in model.graph.node if node.op_type == "Cast"}
    floats = _float32_tensors(model)
    source = {}
    for node in model.graph.node:
        inner = producer.get(node.input[0]) if node.op_type == "Cast" else None
        if (inner is not None and inner.op_type == "Cast" and to[node.name] == onnx.TensorProto.FLOAT
                and to[inner.name] == onnx.TensorProto.FLOAT16 and inner.input[0] in floats):
            source[node.output[0]] = inner.input[0]
    if not source:
        return 0
    outputs = {o.name for o in model.graph.output}  # a graph output keeps its Cast and its name
    for node in model.graph.node:
        for i, name in enumerate(node.input):
            node.input[i] = source.get(name, name)
    used = {name for node in model.graph.node for name in node.input} | outputs
    dead = [n for n in model.graph.node if n.op_type == "Cast" and not any(o in used for o in n.output)]
    while dead:
        for node in dead:
            model.graph.node.remove(node)
        used = {name for node in model.graph.node for name in node.input} | outputs
        dead = [n for n in model.graph.node if n.op_type == "Cast" and not any(o in used for o in n.output)]
    return len(source)


def _float32_tensors(model: onnx.ModelProto) -> set[str]:
    """Names of the float32 tensors, by onnx's type inference (the converter's own value_info is
    not trusted: see drop_stale_initializer_types)."""
    inferred = onnx.shape_inference.infer_shapes(model)
    values = list(inferred.graph.input) + list(inferred.graph.value_info) + list(inferred.graph.output)
    floats = {v.name for v in values if v.type.tensor_type.elem_type == onnx.TensorProto.FLOAT}
    return floats | {t.name for t in model.graph.initializer if t.data_type == onnx.TensorProto.FLOAT}

