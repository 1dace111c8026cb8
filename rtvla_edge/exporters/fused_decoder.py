"""The decoder graph in onnxruntime's fused decoder ops, built from the weights (not traced).

    per layer:  [Skip]SimplifiedLayerNormalization -> MatMul(qkv packed) -> GroupQueryAttention
                (rotary inside, KV appended inside) -> MatMul(o) -> SkipSimplifiedLayerNormalization
                -> MatMul(gate), MatMul(up) -> Sigmoid, Mul, Mul -> MatMul(down)
    after:      SkipSimplifiedLayerNormalization -> last position -> Gemm(transB=1) over the head

Why build instead of trace: the traced graph spells attention as ~45 ops a layer (rotary halves,
concat of the past, repeat of the KV heads, scores, mask, softmax), and at a decode step each of
them is a kernel dispatch on a tensor of a few hundred floats: with 4-bit weights that dispatch
overhead, not the weight bytes, decides the per-token time. onnxruntime's contrib ops do the same
arithmetic in ~11 nodes a layer, the form onnxruntime-genai's model builder writes.

Same I/O contract as the traced graph (`exporters/decoder.py`: names, dtypes, shapes, a pruned
vocabulary's positions), with one restriction GroupQueryAttention brings: the keys a sequence
attends to are its first `sum(attention_mask)` positions, i.e. the mask is ones, then (for a
shorter sample of a batch) zeros on the right. The runners only ever pass all-ones masks.
`position_ids` are the rotary positions, as in the traced graph.

The weights stay fp32 MatMuls here: `quantize/language.py` turns them into MatMulNBits like any
other graph's, and packs q/k/v (already packed here, as GroupQueryAttention takes them) and gate/up.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from rtvla_edge.core.errors import ExportError
from rtvla_edge.exporters.decoder import decoder_spec

MS_DOMAIN = "com.microsoft"


def unfusable_reason(transformer) -> str | None:
    """Why GroupQueryAttention cannot run this decoder, or None: its CPU kernel takes head sizes
    that are multiples of 16 only (onnxruntime 1.32: "head_size shall be a multiple of 16")."""
    if transformer.head_dim % 16:
        return f"GroupQueryAttention needs a head_dim that is a multiple of 16, this decoder's is {transformer.head_dim}"
    return None


FUSED_ATTENTION = "GroupQueryAttention"  # the manifest's decoder "attention" for a graph built here
FUSED_MASK = ("1 for every past and new position to attend to: ones, then zeros on the right only "
              "(GroupQueryAttention attends to each sequence's first sum(mask) positions)")


def describe_fused(entry: dict) -> None:
    """A fused decoder's manifest entry (JSON): the attention it runs and the narrower attention_mask it takes."""
    entry["attention"] = FUSED_ATTENTION
    entry["inputs"] = [{**t, "description": FUSED_MASK} if t["name"] == "attention_mask" else t
                       for t in entry["inputs"]]


def fuse_spec(spec) -> None:
    """`describe_fused` on a GraphSpec, before the manifest is written from it."""
    spec.metadata["attention"] = FUSED_ATTENTION
    spec.inputs = [dataclasses.replace(t, description=FUSED_MASK) if t.name == "attention_mask" else t
                   for t in spec.inputs]


def fused_decoder_graph(decoder, *, max_positions: int, kept_ids: tuple[int, ...] | None = None,
                        opset: int = 18, with_hidden: bool = False, external_data: Path | None = None) -> onnx.ModelProto:
    """The decoder (rtvla_edge.models.decoder.Decoder) as one fused ONNX graph; see the module docstring.
    with_hidden: also output `hidden_states`, the final-norm states of every new position (a teacher's
    waypoint heads read its queries'), as the traced graph does.
    external_data: write every weight into this file as it is built, and return a graph that refers to
    it (saved beside it): SimLingo's 2 GB decoder then never sits in memory twice (the checkpoint's
    weights and a protobuf copy), and is written once instead of built in memory and then moved out."""
    cfg = decoder.cfg.transformer
    with _Builder(external_data) as builder:
        return _build(builder, decoder, cfg, max_positions, kept_ids, opset, with_hidden)


def _build(builder: "_Builder", decoder, cfg, max_positions: int, kept_ids, opset: int,
           with_hidden: bool) -> onnx.ModelProto:
    spec = decoder_spec(decoder.cfg, with_hidden=with_hidden, kept=None if kept_ids is None else len(kept_ids))
    table = decoder.embed_tokens.weight.detach().float().numpy()
    head = decoder.head_weight.detach().float().numpy()
    if kept_ids is not None:
        rows = np.asarray(kept_ids, np.int64)
        table, head = table[rows], head[rows]
    table_name = builder.weight("embed_tokens.weight", table)
    head_name = table_name if decoder.lm_head is None else builder.weight("lm_head.weight", head)

    # GroupQueryAttention's lengths: seqlens_k = keys per sequence - 1, total = the mask's width.
    one = builder.constant("one", np.array([1], np.int64))
    keys = builder.node("ReduceSum", ["attention_mask", one], keepdims=0)
    seqlens = builder.node("Cast", [builder.node("Sub", [keys, one])], to=TensorProto.INT32)
    width = builder.node("Gather", [builder.node("Shape", ["attention_mask"]), builder.constant("axis1", np.array(1, np.int64))])
    total = builder.node("Cast", [width], to=TensorProto.INT32)
    cos, sin = _rotary_tables(cfg.head_dim, cfg.rope_theta, max_positions)
    cos_name, sin_name = builder.weight("rotary.cos", cos), builder.weight("rotary.sin", sin)

    embedded = builder.node("Gather", [table_name, "input_ids"], axis=0)
    x = builder.node("Concat", ["inputs_embeds", embedded], axis=1)
    residual, pending = x, None  # pending: the last sub-layer's output, not yet added to the residual
    presents = []
    for i, layer in enumerate(decoder.stack.layers):
        attn = layer.self_attn
        normed, residual = builder.norm(residual, pending, layer.input_layernorm, f"layers.{i}.input_layernorm")
        qkv_weight = np.concatenate([_t(attn.q_proj.weight), _t(attn.k_proj.weight), _t(attn.v_proj.weight)], axis=1)
        qkv = builder.node("MatMul", [normed, builder.weight(f"layers.{i}.qkv_proj.weight", qkv_weight)])
        if attn.q_proj.bias is not None:
            bias = np.concatenate([_b(attn.q_proj.bias), _b(attn.k_proj.bias), _b(attn.v_proj.bias)])
            qkv = builder.node("Add", [qkv, builder.weight(f"layers.{i}.qkv_proj.bias", bias)])
        present_key, present_value = f"present.{i}.key", f"present.{i}.value"
        context = builder.node(
            "GroupQueryAttention",
            [qkv, "", "", f"past_key_values.{i}.key", f"past_key_values.{i}.value", seqlens, total, cos_name, sin_name,
             "position_ids"],
            extra_outputs=[present_key, present_value], domain=MS_DOMAIN,
            num_heads=cfg.heads, kv_num_heads=cfg.kv_heads, scale=float(cfg.head_dim ** -0.5),
            do_rotary=1, rotary_interleaved=0, local_window_size=-1)
        presents += [present_key, present_value]
        pending = builder.node("MatMul", [context, builder.weight(f"layers.{i}.o_proj.weight", _t(attn.o_proj.weight))])
        normed, residual = builder.norm(residual, pending, layer.post_attention_layernorm,
                                        f"layers.{i}.post_attention_layernorm")
        mlp = layer.mlp
        gate = builder.node("MatMul", [normed, builder.weight(f"layers.{i}.gate_proj.weight", _t(mlp.gate_proj.weight))])
        up = builder.node("MatMul", [normed, builder.weight(f"layers.{i}.up_proj.weight", _t(mlp.up_proj.weight))])
        silu = builder.node("Mul", [gate, builder.node("Sigmoid", [gate])])
        pending = builder.node("MatMul", [builder.node("Mul", [silu, up]),
                                          builder.weight(f"layers.{i}.down_proj.weight", _t(mlp.down_proj.weight))])
    hidden, _ = builder.norm(residual, pending, decoder.stack.norm, "norm")
    if with_hidden:  # the final norm writes the graph output itself: no copy of every position's states
        builder.rename(hidden, "hidden_states")
        hidden = "hidden_states"
    # The last position only, as the traced graph: one vocabulary-wide row per call.
    last = builder.node("Slice", [hidden, builder.constant("last_start", np.array([-1], np.int64)),
                                  builder.constant("last_end", np.array([np.iinfo(np.int64).max], np.int64)),
                                  builder.constant("axis1_list", np.array([1], np.int64))])
    flat = builder.node("Reshape", [last, builder.constant("flat_shape", np.array([-1, cfg.hidden], np.int64))])
    scores = builder.node("Gemm", [flat, head_name], transB=1)
    logits_shape = builder.constant("logits_shape", np.array([-1, 1, head.shape[0]], np.int64))
    builder.nodes.append(helper.make_node("Reshape", [scores, logits_shape], ["logits"], name="logits"))

    inputs = [helper.make_tensor_value_info(t.name, _ONNX_TYPE[t.dtype], list(t.shape)) for t in spec.inputs]
    outputs = [helper.make_tensor_value_info(t.name, _ONNX_TYPE[t.dtype], list(t.shape)) for t in spec.outputs]
    graph = helper.make_graph(builder.nodes, "decoder", inputs, outputs, builder.initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset), helper.make_opsetid(MS_DOMAIN, 1)],
                              producer_name="rtvla-edge fused decoder")
    model.ir_version = 9  # onnxruntime 1.32 reads up to 11; 9 keeps older runtimes able to load it
    return model


def head_writes_logits(model: onnx.ModelProto) -> None:
    """Once the LM head is MatMulNBits (quantize/language.py): let it read the last position as
    (B, 1, D) and write `logits` (B, 1, V) itself, dropping the flatten before and the unflatten after.

    Why: a graph output never aliases an intermediate, so the Reshape that makes `logits` copies the
    vocabulary-wide row on every step: 289 us of a ~2.2 ms step on rtvla-small int4 (an onnxruntime
    profile of 60 decode steps). The fp32 head is a Gemm, which takes 2-D input only; MatMulNBits takes
    any leading dims, and the last-position Slice makes axis 1 exactly 1, so both spellings agree."""
    producer = {output: node for node in model.graph.node for output in node.output}
    unflatten = producer["logits"]
    head = producer[unflatten.input[0]]
    flatten = producer[head.input[0]]
    found = (flatten.op_type, head.op_type, unflatten.op_type)
    if found != ("Reshape", "MatMulNBits", "Reshape"):
        raise ExportError(f"fused decoder graph: expected Reshape -> MatMulNBits -> Reshape -> logits at the LM "
                          f"head, found {' -> '.join(found)}")
    head.input[0], head.output[0] = flatten.input[0], "logits"
    model.graph.node.remove(flatten)
    model.graph.node.remove(unflatten)


def _rotary_tables(head_dim: int, theta: float, positions: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions, head_dim / 2) cos and sin, computed as `models/layers.rope_cos_sin` does (fp32)."""
    inv_freq = (1.0 / (theta ** (np.arange(0, head_dim, 2, dtype=np.float32) / head_dim))).astype(np.float32)
    freqs = np.arange(positions, dtype=np.float32)[:, None] * inv_freq[None, :]
    return np.cos(freqs).astype(np.float32), np.sin(freqs).astype(np.float32)


def _t(weight) -> np.ndarray:
    """A torch Linear weight (out, in) as the (in, out) matrix a MatMul multiplies by."""
    return np.ascontiguousarray(weight.detach().float().numpy().T)


def _b(bias) -> np.ndarray:
    return bias.detach().float().numpy()


_ONNX_TYPE = {"float32": TensorProto.FLOAT, "int64": TensorProto.INT64}


EXTERNAL_ALIGNMENT = 4096  # each weight starts on a page, so onnxruntime may map it in place
EXTERNAL_MIN_BYTES = 1024  # smaller tensors (norm weights, constants) stay in the graph, as onnx.save does


class _Builder:
    """Nodes and initializers under generated names, in topological order; weights in the graph, or
    streamed into an external data file (`fused_decoder_graph(external_data=)`)."""

    def __init__(self, external_data: Path | None = None):
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._count = 0
        self._location = None if external_data is None else Path(external_data).name
        self._data = None if external_data is None else open(external_data, "wb")

    def __enter__(self) -> "_Builder":
        return self

    def __exit__(self, *exc) -> None:
        if self._data is not None:
            self._data.close()

    def weight(self, name: str, array: np.ndarray) -> str:
        array = np.ascontiguousarray(array)
        if self._data is None or array.nbytes < EXTERNAL_MIN_BYTES:
            self.initializers.append(numpy_helper.from_array(array, name))
            return name
        offset = -self._data.tell() % EXTERNAL_ALIGNMENT + self._data.tell()
        self._data.seek(offset)
        self._data.write(array.data)
        tensor = onnx.TensorProto(name=name, data_type=helper.np_dtype_to_tensor_dtype(array.dtype), dims=array.shape,
                                  data_location=TensorProto.EXTERNAL)
        for key, value in (("location", self._location), ("offset", str(offset)), ("length", str(array.nbytes))):
            tensor.external_data.add(key=key, value=value)
        self.initializers.append(tensor)
        return name

    def constant(self, name: str, array: np.ndarray) -> str:
        return self.weight(f"const.{name}", array)

    def node(self, op: str, inputs: list[str], *, extra_outputs: list[str] = (), domain: str = "", **attrs) -> str:
        self._count += 1
        name = f"{op}_{self._count}"
        output = f"{name}.out"
        self.nodes.append(helper.make_node(op, inputs, [output, *extra_outputs], name=name, domain=domain, **attrs))
        return output

    def rename(self, output: str, name: str) -> None:
        """Give a node's output another name (a graph output's); no node reads it yet."""
        node = next(n for n in self.nodes if output in n.output)
        node.output[list(node.output).index(output)] = name

    def norm(self, residual: str, pending: str | None, norm, name: str) -> tuple[str, str]:
        """RMSNorm of residual (+ pending, when a sub-layer's output waits to be added): (normed, new residual)."""
        weight = self.weight(f"{name}.weight", norm.weight.detach().float().numpy())
        if pending is None:
            return self.node("SimplifiedLayerNormalization", [residual, weight], axis=-1, epsilon=float(norm.eps),
                             stash_type=1), residual
        self._count += 1
        node = f"SkipSimplifiedLayerNormalization_{self._count}"
        normed, summed = f"{node}.out", f"{node}.sum"
        self.nodes.append(helper.make_node("SkipSimplifiedLayerNormalization", [residual, pending, weight],
                                           [normed, "", "", summed], name=node, domain=MS_DOMAIN,
                                           epsilon=float(norm.eps)))
        return normed, summed
