"""Weight-only quantization of the language graphs (decoder, resampler): onnx model -> onnx model.

    decoder:   rebuilt in onnxruntime's fused decoder ops first (`quantize_decoder`,
               `exporters/fused_decoder.py`), then its MatMuls quantized as below

    int8: every constant-weight MatMul as MatMulNBits, 8-bit, block 32, accuracy_level 4
    int4: the same at 4 bits
    both: the decoder's LM head too, and the token-embedding lookup served from the LM head's
          quantized table (GatherBlockQuantized): one table in the bundle, read by both ends

Why MatMulNBits with accuracy_level 4: the kernel then quantizes the activations per block to
int8 and runs an int8 dot product (VNNI/AMX where the CPU has them). Without it an 8-bit
MatMulNBits dequantizes to fp32 on every call: 312 ms/token on rtvla-small against 5.3 with it.

The LM head. The exporter writes it as Gemm(transB=1) over the tied (V, D) table (a MatMul would
make onnxruntime fold a transposed 151,655-row copy at load). onnxruntime's 4/8-bit quantizer
skips Gemm, so `lm_head_as_matmul` first rewrites it as MatMul(hidden, W^T) with a transposed
initializer. That copy lives only inside this pass: MatMulNBits stores its weight as
(N=V, blocks, bytes), i.e. row-major in the vocabulary again, and the Gather's fp32 table is then
dropped for a GatherBlockQuantized over the same bytes.
"""

from __future__ import annotations

import logging

import numpy as np
import onnx
from onnx import helper, numpy_helper

from rtvla_edge.core.errors import ExportError
from rtvla_edge.quantize.rewrites import drop_unused_initializers, reciprocal_sqrt_as_div

BLOCK_SIZE = 32
ACCURACY_LEVEL = 4  # int8 activations per block: the fast path; see the module docstring
MS_DOMAIN = "com.microsoft"


def lm_head_as_matmul(model: onnx.ModelProto) -> str | None:
    """Rewrite the LM head Gemm(A, W, transB=1) as MatMul(A, W^T); returns the table's name.

    The head is recognised by its weight, the initializer the token-embedding Gather reads (tied
    embeddings), or the only Gemm without bias (untied); None when the graph has no such Gemm.
    """
    inits = {t.name: t for t in model.graph.initializer}
    gathered = {n.input[0] for n in model.graph.node if n.op_type == "Gather" and n.input[0] in inits}
    gemms = [n for n in model.graph.node if n.op_type == "Gemm" and n.input[1] in inits and len(n.input) < 3]
    heads = [n for n in gemms if n.input[1] in gathered] or gemms
    if not heads:
        return None
    if len(heads) > 1:
        raise ExportError(f"decoder graph: {len(heads)} bias-free Gemm nodes; expected one LM head")
    head = heads[0]
    attrs = {a.name: helper.get_attribute_value(a) for a in head.attribute}
    if attrs.get("transA", 0) or attrs.get("alpha", 1.0) not in (1.0,) and attrs.get("alpha") != 0:
        raise ExportError(f"decoder graph: LM head {head.name} has transA/alpha the rewrite does not handle: {attrs}")
    table = head.input[1]
    weight = numpy_helper.to_array(inits[table])
    if not attrs.get("transB", 0):
        weight = weight.T  # already (D, V): nothing to transpose back
    transposed = numpy_helper.from_array(np.ascontiguousarray(weight.T), table + ".lm_head_T")
    model.graph.initializer.append(transposed)
    matmul = helper.make_node("MatMul", [head.input[0], transposed.name], list(head.output), name=head.name + "_matmul")
    _replace_node(model, head, [matmul])
    return table


EMBEDDINGS = ("shared", "fp16", "fp32")


def pack_sibling_matmuls(model: onnx.ModelProto) -> int:
    """MatMuls that read the same activation with constant 2-D weights (q/k/v; gate/up) become one
    MatMul over the weights concatenated along N, then a Split; returns how many MatMuls went away.

    Why: at accuracy_level 4 every MatMulNBits quantizes its input to int8 blocks before the dot
    products, so three siblings quantize the same row three times, and each call is a dispatch
    over the thread pool. Blocks run along K within one output column, so the packed weight
    quantizes to exactly the bytes the siblings would have had: same numbers, fewer nodes.
    """
    inits = {t.name: t for t in model.graph.initializer}
    groups: dict[str, list] = {}
    for node in model.graph.node:
        if node.op_type == "MatMul" and node.input[1] in inits and len(inits[node.input[1]].dims) == 2:
            groups.setdefault(node.input[0], []).append(node)
    removed = 0
    for activation, nodes in groups.items():
        if len(nodes) < 2 or len({inits[n.input[1]].dims[0] for n in nodes}) != 1:
            continue
        weights = [numpy_helper.to_array(inits[n.input[1]]) for n in nodes]
        name = nodes[0].name + "_packed"
        # named after its members' weights, so a rule on weight names (quantize_weights' eight_bit) sees them
        packed = numpy_helper.from_array(np.concatenate(weights, axis=1), "+".join(n.input[1] for n in nodes))
        sizes = numpy_helper.from_array(np.array([w.shape[1] for w in weights], np.int64), name + ".split")
        model.graph.initializer.extend([packed, sizes])
        matmul = helper.make_node("MatMul", [activation, packed.name], [name + ".out"], name=name)
        split = helper.make_node("Split", [matmul.output[0], sizes.name], [n.output[0] for n in nodes], axis=-1,
                                 name=name + "_split")
        _replace_node(model, nodes[0], [matmul, split])
        for node in nodes[1:]:
            model.graph.node.remove(node)
        removed += len(nodes) - 1
    return removed


def quantize_weights(model: onnx.ModelProto, bits: int, *, block_size: int = BLOCK_SIZE,
                     accuracy_level: int = ACCURACY_LEVEL, symmetric: bool = False,
                     embedding: str = "shared", pack_siblings: bool = True, eight_bit: tuple[str, ...] = ()) -> dict:
    """Every constant-weight MatMul (and the LM head) as MatMulNBits; returns the recipe.

    eight_bit: at 4 bits, the MatMuls whose weight's name contains one of these fragments take 8 bits
    (zero points, as 8-bit weights always have): the tensors a recipe keeps at higher precision.
    embedding: "shared" (the default): the lookup reads the LM head's quantized table
    (GatherBlockQuantized); "fp16": its own fp16 copy of the table (Gather + Cast); "fp32": its own
    fp32 table as exported. benchmarks/embedding_table.py measures what each costs.
    pack_siblings: `pack_sibling_matmuls` first (same numbers, fewer nodes).
    """
    from onnxruntime.quantization.matmul_nbits_quantizer import DefaultWeightOnlyQuantConfig, MatMulNBitsQuantizer

    if bits not in (4, 8):
        raise ExportError(f"MatMulNBits weights: expected 4 or 8 bits, found {bits}")
    if embedding not in EMBEDDINGS:
        raise ExportError(f"embedding lookup: expected one of {EMBEDDINGS}, found {embedding!r}")
    table = lm_head_as_matmul(model)
    head_weight = None if table is None else table + ".lm_head_T"
    weights_before = _matmul_weights(model)
    packed = pack_sibling_matmuls(model) if pack_siblings else 0
    # x * (1 / sqrt(v)) -> x / sqrt(v): the spelling onnxruntime's SimplifiedLayerNormFusion matches,
    # so each RMSNorm runs as one kernel instead of seven (the driving pass's own rewrite, reused).
    norms = reciprocal_sqrt_as_div(model)
    higher = [n.name for n in model.graph.node if n.op_type == "MatMul" and bits == 4
              and any(fragment in n.input[1] for fragment in eight_bit)]
    if higher:  # first the 8-bit ones, every other node excluded; the 4-bit pass then finds MatMuls left
        _matmul_nbits(model, MatMulNBitsQuantizer, DefaultWeightOnlyQuantConfig(
            block_size=block_size, is_symmetric=False, accuracy_level=accuracy_level, bits=8,
            op_types_to_quantize=("MatMul",)), exclude=[n.name for n in model.graph.node if n.name not in higher])
    _matmul_nbits(model, MatMulNBitsQuantizer, DefaultWeightOnlyQuantConfig(
        block_size=block_size, is_symmetric=symmetric, accuracy_level=accuracy_level, bits=bits,
        op_types_to_quantize=("MatMul",)))
    nbits = [n for n in model.graph.node if n.op_type == "MatMulNBits"]
    left = _matmul_weights(model)
    if left:
        raise ExportError(f"MatMulNBits quantizer left constant-weight MatMuls unquantized: {sorted(left)}")
    lookup = "none"
    if table is not None:
        if embedding == "shared":
            lookup = _share_embedding(model, table, head_weight, bits, block_size)
        elif embedding == "fp16":
            lookup = _fp16_embedding(model, table)
        else:
            lookup = "fp32 Gather (its own table)"
    drop_unused_initializers(model)
    return {
        "op": "MatMulNBits", "bits": bits, "block_size": block_size, "accuracy_level": accuracy_level,
        "symmetric": symmetric, "weights_quantized": len(weights_before), "nodes": len(nbits),
        **({"eight_bit": {"weights": list(eight_bit), "nodes": len(higher)}} if higher else {}),
        "packed_siblings": packed, "rms_norms_respelled": norms,
        "lm_head": "MatMulNBits" if head_weight in weights_before else "none",
        "embedding": lookup,
        # Weight-only: nothing with a constant weight is left unquantized (checked above); these run
        # in fp32 because they have no weight to quantize, and the activations between ops stay fp32.
        "kept_fp32": ["RMSNorm (SimplifiedLayerNormalization)", "rotary embedding",
                      "attention scores and weighted values (activation x activation MatMuls)", "softmax",
                      "residual sums", "KV cache"],
    }


def _matmul_nbits(model: onnx.ModelProto, quantizer_class, config, exclude=()) -> None:
    """onnxruntime's MatMulNBits pass over `model`, in place, quietly (it logs every node at INFO)."""
    quantizer = quantizer_class(model, algo_config=config, nodes_to_exclude=list(exclude))
    log = logging.getLogger("onnxruntime.quantization.matmul_nbits_quantizer")
    level = log.level
    log.setLevel(logging.WARNING)
    try:
        quantizer.process()
    finally:
        log.setLevel(level)
    model.CopyFrom(quantizer.model.model)


DECODER_LAYOUT = "fused: GroupQueryAttention, SkipSimplifiedLayerNormalization"
# The fused decoder's recipe per bit width (quantize_weights' options), chosen from the front that
# benchmarks/language_front.py measures on the trained judges (README, "The language recipe front").
# At 4 bits, zero points and the q/k/v and down projections at 8 bits: on SmolLM2-135M (as imported /
# off its grid) mean KL 0.137 / 0.146 against 0.351 / 0.419 for symmetric 4-bit everywhere, for 5% more
# bytes (rtvla-small's decoder 65.1 vs 60.2 MB) and no measurable time per token. Neither meets the
# int4 gate (kl_mean <= 0.05): the gates then keep such a decoder out of a shipped bundle.
DECODER_RECIPES = {
    8: {"symmetric": False},
    4: {"symmetric": False, "eight_bit": ("qkv_proj", "down_proj")},
}


def quantize_decoder(decoder, bits: int, *, max_positions: int, kept_ids: tuple[int, ...] | None = None,
                     opset: int = 18, recipe: dict | None = None) -> tuple[onnx.ModelProto, dict]:
    """A torch Decoder -> its fused graph with `bits`-bit MatMulNBits weights, and the recipe.

    recipe: quantize_weights' options (default DECODER_RECIPES[bits], the one chosen from the
    measured front); benchmarks/language_front.py passes others to measure them.

    Why the fused graph at reduced precision: once the weights are 4-bit, a decode step of the traced
    graph (~45 small ops a layer) spends more time dispatching ops than reading weights. On
    rtvla-small (benchmarks/vocab_decode.py --int4, README): 2.23 ms/token at the full vocabulary and
    0.79 with 8,192 kept ids, where the traced int4 graph took 4.19 and 1.52 (an earlier run of the
    same script). The fp32 export stays traced: there the LM head's bytes dominate.
    """
    from rtvla_edge.exporters.fused_decoder import fused_decoder_graph, head_writes_logits

    model = fused_decoder_graph(decoder, max_positions=max_positions, kept_ids=kept_ids, opset=opset)
    recipe = quantize_weights(model, bits, **(DECODER_RECIPES[bits] if recipe is None else recipe))
    head_writes_logits(model)
    drop_unused_initializers(model)  # the two Reshapes' shapes
    return model, {"layout": DECODER_LAYOUT, **recipe}


def _share_embedding(model: onnx.ModelProto, table: str, head_weight: str, bits: int, block_size: int) -> str:
    """Replace Gather(table, ids) with GatherBlockQuantized over the LM head's MatMulNBits inputs.

    MatMulNBits holds B as (V, blocks, bytes) uint8, scales (V, blocks), zero points
    (V, ceil(blocks * bits / 8)); GatherBlockQuantized wants the same bytes as (V, blocks * bytes)
    with quantize_axis 1: one Reshape of the weight (a view: onnxruntime's CPU Reshape aliases its
    input, checked by resident memory in benchmarks/precision.py), scales and zero points as they are.
    """
    head = next(n for n in model.graph.node if n.op_type == "MatMulNBits" and n.input[1].startswith(head_weight))
    inits = {t.name: t for t in model.graph.initializer}
    packed = inits[head.input[1]]
    vocab, blocks, blob = packed.dims
    gathers = [n for n in model.graph.node if n.op_type == "Gather" and n.input[0] == table]
    shape = numpy_helper.from_array(np.array([vocab, blocks * blob], np.int64), head.input[1] + ".rows_shape")
    model.graph.initializer.append(shape)
    reshape = helper.make_node("Reshape", [head.input[1], shape.name], [head.input[1] + ".rows"],
                               name=head.name + "_rows_for_embedding")
    replaced = []
    for gather in gathers:
        axis = next((helper.get_attribute_value(a) for a in gather.attribute if a.name == "axis"), 0)
        if axis != 0:
            raise ExportError(f"embedding Gather {gather.name}: expected axis 0, found {axis}")
        inputs = [reshape.output[0], gather.input[1], head.input[2]] + ([head.input[3]] if len(head.input) > 3 else [])
        replaced.append((gather, helper.make_node(
            "GatherBlockQuantized", inputs, list(gather.output), name=gather.name + f"_Q{bits}", domain=MS_DOMAIN,
            bits=bits, block_size=block_size, gather_axis=0, quantize_axis=1)))
    hidden = next(helper.get_attribute_value(a) for a in head.attribute if a.name == "K")
    if blocks * block_size != hidden:
        raise ExportError(f"embedding width {hidden} is not a multiple of block {block_size}: rows would need a Slice")
    for i, (gather, node) in enumerate(replaced):
        _replace_node(model, gather, ([reshape] if i == 0 else []) + [node])
    return f"GatherBlockQuantized on the LM head's {bits}-bit table (shared)"


def _fp16_embedding(model: onnx.ModelProto, table: str) -> str:
    """Gather(table) -> Gather(table as fp16) + Cast to fp32: the alternative to sharing, measured."""
    inits = {t.name: t for t in model.graph.initializer}
    half = numpy_helper.from_array(numpy_helper.to_array(inits[table]).astype(np.float16), table + ".fp16")
    model.graph.initializer.append(half)
    for gather in [n for n in model.graph.node if n.op_type == "Gather" and n.input[0] == table]:
        rows = gather.output[0] + ".fp16"
        cast = helper.make_node("Cast", [rows], [gather.output[0]], to=onnx.TensorProto.FLOAT, name=gather.name + "_to_fp32")
        lookup = helper.make_node("Gather", [half.name, gather.input[1]], [rows], name=gather.name + "_fp16",
                                  **{a.name: helper.get_attribute_value(a) for a in gather.attribute})
        _replace_node(model, gather, [lookup, cast])
    return "fp16 Gather (its own fp16 copy of the table) + Cast"


def _matmul_weights(model: onnx.ModelProto) -> set[str]:
    inits = {t.name for t in model.graph.initializer}
    return {n.input[1] for n in model.graph.node if n.op_type == "MatMul" and n.input[1] in inits}


def _replace_node(model: onnx.ModelProto, old: onnx.NodeProto, new: list[onnx.NodeProto]) -> None:
    """Put `new` where `old` was, so the node list stays topologically sorted."""
    nodes = list(model.graph.node)
    i = next(j for j, n in enumerate(nodes) if n is old or n == old)
    nodes[i:i + 1] = new
    del model.graph.node[:]
    model.graph.node.extend(nodes)
