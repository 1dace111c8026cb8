"""Graph passes on exported ONNX: rewrite patterns the exporter spells out op by op into fused kernels.

fuse_patch_rope: EVA-02's 2D RoPE on the patch tokens, as torch.export writes it per q and per k
of every block (`models.eva02.apply_patch_rope`):

    cls     = Slice(x, 0:1, axis 2)                                x (B, heads, 1 + N, head_dim)
    patches = Slice(x, 1:, axis 2)
    rot     = Reshape(Concat(Unsqueeze(-patches[..., 1::2]), Unsqueeze(patches[..., 0::2]), axis -1))
    out     = Concat(cls, patches * rope_cos + rot * rope_sin, axis 2)      13 nodes, 13 passes over x

becomes one onnxruntime `com.microsoft.RotaryEmbedding(x, position_ids, cos_cache, sin_cache,
interleaved=1)`: its interleaved rotation is exactly `rotate_interleaved`, and since EVA's tables
repeat every angle twice (`eva_rope_table`), its half-width caches are the tables' even columns.
The cls token is position 0 of the caches, a row of cos 1 and sin 0, so it passes unchanged; patch
i is position i + 1. A match is rewritten only after every piece of the pattern checked out (the
slice bounds, the rotation's steps and signs, the repeated columns); anything else is left alone.

position_ids are spelled out per token, (B, 1 + N) = Expand(arange(1 + N), [B, 1]), not as
onnxruntime's shorthand, a (1,) start offset: OpenVINO's ONNX frontend (2026.4) reads that
offset differently and rotates q and k wrongly with no error (attention logits 51% off on
rtvla-small; benchmarks/results/openvino_int8_probe-*.txt), while explicit ids agree with
onnxruntime to 1e-7. onnxruntime wants the ids' first dim to equal the batch, hence the Expand.
The graph needs a runtime with onnxruntime's contrib ops (onnxruntime, OpenVINO).
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper

from rtvla_edge.runtime.gated_targets import ROTARY_POSITION_IDS

CONTRIB = "com.microsoft"
# What the manifest records of a pass beside its rewrites: the runtime refuses, on OpenVINO, a fused
# RoPE without this record (runtime/gated_targets.py: made before the per-token position ids).
PASS_RECORDS = {"fuse_patch_rope": {"rotary_position_ids": ROTARY_POSITION_IDS}}
INT64_MAX = np.iinfo(np.int64).max


class _Graph:
    """Lookups over one graph: producers, consumers, constant values."""

    def __init__(self, graph: onnx.GraphProto):
        self.graph = graph
        self.producer = {out: node for node in graph.node for out in node.output}
        self.initializers = {t.name: t for t in graph.initializer}
        self.constants = {node.output[0]: node for node in graph.node if node.op_type == "Constant"}

    def value(self, name: str) -> np.ndarray | None:
        if name in self.initializers:
            return numpy_helper.to_array(self.initializers[name])
        node = self.constants.get(name)
        if node is not None and node.attribute and node.attribute[0].name == "value":
            return numpy_helper.to_array(node.attribute[0].t)
        return None

    def made_by(self, name: str, op_type: str) -> onnx.NodeProto | None:
        node = self.producer.get(name)
        return node if node is not None and node.op_type == op_type else None


def _attr(node: onnx.NodeProto, name: str, default=None):
    for attribute in node.attribute:
        if attribute.name == name:
            return helper.get_attribute_value(attribute)
    return default


def _slice(g: _Graph, node: onnx.NodeProto | None) -> tuple[str, int, int, int, int] | None:
    """(data, start, end, axis, step) of a one-axis Slice with constant bounds, else None."""
    if node is None or node.op_type != "Slice" or len(node.input) < 3:
        return None
    values = [g.value(name) for name in node.input[1:]]
    if any(v is None or v.size != 1 for v in values):
        return None
    start, end = int(values[0].item()), int(values[1].item())
    axis = int(values[2].item()) if len(values) > 2 else 0
    step = int(values[3].item()) if len(values) > 3 else 1
    return node.input[0], start, end, axis, step


def _is_rotation_of(g: _Graph, name: str, patches: str) -> bool:
    """`name` = Reshape(Concat(Unsqueeze(Neg(patches[..., 1::2])), Unsqueeze(patches[..., 0::2]), axis=-1))."""
    reshape = g.made_by(name, "Reshape")
    stack = reshape and g.made_by(reshape.input[0], "Concat")
    if not stack or len(stack.input) != 2 or _attr(stack, "axis") != -1:
        return False
    first, second = (g.made_by(i, "Unsqueeze") for i in stack.input)
    negated = first and g.made_by(first.input[0], "Neg")
    if not (negated and second):
        return False
    odd, even = _slice(g, g.producer.get(negated.input[0])), _slice(g, g.producer.get(second.input[0]))
    return (odd is not None and even is not None and odd[0] == even[0] == patches
            and odd[1:] in ((1, INT64_MAX, -1, 2), (1, INT64_MAX, 3, 2))
            and even[1:] in ((0, INT64_MAX, -1, 2), (0, INT64_MAX, 3, 2)))


def _half_table(table: np.ndarray | None) -> np.ndarray | None:
    """The even columns of a (N, head_dim) table whose columns come in equal pairs, else None."""
    if table is None or table.ndim != 2 or table.shape[1] % 2 or not np.array_equal(table[:, 0::2], table[:, 1::2]):
        return None
    return table[:, 0::2]


def _match_rope(g: _Graph, concat: onnx.NodeProto):
    """(x, cos (N, hd/2), sin (N, hd/2), cos name, sin name) when `concat` ends a patch RoPE, else None."""
    if concat.op_type != "Concat" or len(concat.input) != 2 or _attr(concat, "axis") != 2:
        return None
    cls, add = _slice(g, g.producer.get(concat.input[0])), g.made_by(concat.input[1], "Add")
    if cls is None or add is None or cls[1:] != (0, 1, 2, 1):
        return None
    muls = [g.made_by(name, "Mul") for name in add.input]
    if not all(muls):
        return None
    for cos_mul, sin_mul in (muls, muls[::-1]):
        patch_input, cos_name = cos_mul.input if g.value(cos_mul.input[1]) is not None else cos_mul.input[::-1]
        rot_input, sin_name = sin_mul.input if g.value(sin_mul.input[1]) is not None else sin_mul.input[::-1]
        patches = _slice(g, g.producer.get(patch_input))
        if patches is None or patches[0] != cls[0] or patches[1:] != (1, INT64_MAX, 2, 1):
            continue
        cos, sin = _half_table(g.value(cos_name)), _half_table(g.value(sin_name))
        if cos is None or sin is None or cos.shape != sin.shape or not _is_rotation_of(g, rot_input, patch_input):
            continue
        return cls[0], cos, sin, cos_name, sin_name
    return None


def fuse_patch_rope(model: onnx.ModelProto) -> int:
    """Rewrite every patch RoPE in `model` (in place) into RotaryEmbedding; returns how many."""
    g = _Graph(model.graph)
    caches: dict[tuple[str, str], tuple[str, str]] = {}  # one pair of caches per pair of tables
    positions = {}  # per cos cache: arange over its rows, (1, 1 + N)
    rewrites = {}
    for node in model.graph.node:
        match = _match_rope(g, node)
        if match is None:
            continue
        x, cos, sin, cos_name, sin_name = match
        if (cos_name, sin_name) not in caches:
            cos_cache, sin_cache = f"{cos_name}.rotary_cache", f"{sin_name}.rotary_cache"
            # Position 0 is the cls token: cos 1, sin 0 leaves it as it is.
            model.graph.initializer.extend([
                numpy_helper.from_array(np.vstack([np.ones_like(cos[:1]), cos]).astype(np.float32), cos_cache),
                numpy_helper.from_array(np.vstack([np.zeros_like(sin[:1]), sin]).astype(np.float32), sin_cache),
            ])
            caches[(cos_name, sin_name)] = (cos_cache, sin_cache)
            positions[cos_cache] = f"{cos_cache}.positions"
            model.graph.initializer.append(numpy_helper.from_array(np.arange(len(cos) + 1, dtype=np.int64)[None],
                                                                   positions[cos_cache]))
        rewrites[node.output[0]] = (x, *caches[(cos_name, sin_name)])
    if not rewrites:
        return 0
    one = "rtvla.rotary_one"
    model.graph.initializer.append(numpy_helper.from_array(np.ones(1, np.int64), one))
    nodes, position_ids = [], {}  # per cache: the (B, 1 + N) ids, made from the batch of its first q
    for node in model.graph.node:
        target = rewrites.get(node.output[0]) if node.op_type == "Concat" else None
        if target is None:
            nodes.append(node)
            continue
        x, cos_cache, sin_cache = target
        if cos_cache not in position_ids:  # every q and k of the graph has the input's batch
            ids = position_ids[cos_cache] = f"{cos_cache}.position_ids"
            nodes += [helper.make_node("Shape", [x], [f"{ids}.batch"], name=f"{ids}.batch", start=0, end=1),
                      helper.make_node("Concat", [f"{ids}.batch", one], [f"{ids}.batch_by_one"],
                                       name=f"{ids}.batch_by_one", axis=0),
                      helper.make_node("Expand", [positions[cos_cache], f"{ids}.batch_by_one"], [ids], name=ids)]
        nodes.append(helper.make_node("RotaryEmbedding", [x, position_ids[cos_cache], cos_cache, sin_cache],
                                      [node.output[0]], name=f"{node.name}/rotary", domain=CONTRIB, interleaved=1))
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    if not any(op.domain == CONTRIB for op in model.opset_import):
        model.opset_import.append(helper.make_opsetid(CONTRIB, 1))
    remove_dead_code(model)
    return len(rewrites)


def remove_dead_code(model: onnx.ModelProto) -> None:
    """Drop nodes and initializers that no graph output depends on."""
    graph = model.graph
    needed = {out.name for out in graph.output}
    kept = []
    for node in reversed(graph.node):
        if any(out in needed for out in node.output):
            kept.append(node)
            needed.update(node.input)
    del graph.node[:]
    graph.node.extend(reversed(kept))
    unused = [t for t in graph.initializer if t.name not in needed]
    for tensor in unused:
        graph.initializer.remove(tensor)
