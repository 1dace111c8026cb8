"""The language graphs' MatMulNBits pass: LM head rewritten from Gemm, one quantized table serving
both the LM head and the embedding lookup, nothing left in fp32 that the recipe says it quantized."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from rtvla_edge.core.errors import ExportError
from rtvla_edge.quantize.language import lm_head_as_matmul, quantize_weights

VOCAB, HIDDEN = 300, 64


def tied_head_graph(seed: int = 0, with_layer: bool = True) -> onnx.ModelProto:
    """Gather(table, ids) -> emb and Gemm(h, table, transB=1) -> logits: the exporter's tied layout;
    with_layer puts one ordinary MatMul layer before the head (h = x @ layer), else h = x."""
    rng = np.random.default_rng(seed)
    table = rng.standard_normal((VOCAB, HIDDEN)).astype(np.float32)
    layer = rng.standard_normal((HIDDEN, HIDDEN)).astype(np.float32)
    nodes = [helper.make_node("Gather", ["table", "ids"], ["emb"]),
             helper.make_node("Gemm", ["h" if with_layer else "x", "table"], ["logits"], transB=1)]
    inits = [numpy_helper.from_array(table, "table")]
    if with_layer:
        nodes.insert(1, helper.make_node("MatMul", ["x", "layer"], ["h"]))
        inits.append(numpy_helper.from_array(layer, "layer"))
    graph = helper.make_graph(
        nodes, "tied",
        [helper.make_tensor_value_info("ids", TensorProto.INT64, [None]),
         helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, HIDDEN])],
        [helper.make_tensor_value_info("emb", TensorProto.FLOAT, [None, HIDDEN]),
         helper.make_tensor_value_info("logits", TensorProto.FLOAT, [None, VOCAB])], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18), helper.make_opsetid("com.microsoft", 1)])


def run(model: onnx.ModelProto, feed: dict) -> list[np.ndarray]:
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, feed)


@pytest.mark.parametrize("bits", [4, 8])
def test_embedding_lookup_reads_exactly_the_lm_heads_quantized_table(bits):
    model = tied_head_graph(with_layer=False)
    recipe = quantize_weights(model, bits, accuracy_level=0)  # level 0: fp32 products, no activation rounding
    # x = I: logits = I @ table_q^T, the head's dequantized table, column by column.
    emb, logits = run(model, {"ids": np.arange(VOCAB), "x": np.eye(HIDDEN, dtype=np.float32)})
    table = numpy_helper.to_array(tied_head_graph().graph.initializer[0])
    assert recipe["embedding"].startswith("GatherBlockQuantized") and recipe["lm_head"] == "MatMulNBits"
    np.testing.assert_array_equal(emb, logits.T)  # one table, read by both ends
    error = np.abs(emb - table).max()
    assert 0 < error < {4: 0.3, 8: 0.02}[bits]  # quantized at that width, not the fp32 table


@pytest.mark.parametrize("bits", [4, 8])
def test_the_bundle_holds_one_table_and_no_fp32_matmul_weight(bits):
    model = tied_head_graph()
    quantize_weights(model, bits)
    ops = [n.op_type for n in model.graph.node]
    assert "Gemm" not in ops and "Gather" not in ops and "MatMul" not in ops
    assert ops.count("MatMulNBits") == 2 and ops.count("GatherBlockQuantized") == 1
    # No float (V, D) or (D, V) table survives: neither the Gather's own nor the pass's transposed copy.
    big_float = [t.name for t in model.graph.initializer
                 if t.data_type == TensorProto.FLOAT and VOCAB in t.dims and HIDDEN in t.dims]
    assert big_float == []
    head = next(n for n in model.graph.node if n.op_type == "MatMulNBits" and "table" in n.input[1])
    gather = next(n for n in model.graph.node if n.op_type == "GatherBlockQuantized")
    reshape = next(n for n in model.graph.node if n.op_type == "Reshape")
    assert reshape.input[0] == head.input[1] and gather.input[0] == reshape.output[0]
    assert gather.input[2] == head.input[2]  # the same scales
    onnx.checker.check_model(model, full_check=True)


def test_without_the_rewrite_onnxruntimes_quantizer_leaves_the_gemm_head_in_fp32():
    from onnxruntime.quantization.matmul_nbits_quantizer import DefaultWeightOnlyQuantConfig, MatMulNBitsQuantizer

    quantizer = MatMulNBitsQuantizer(tied_head_graph(), algo_config=DefaultWeightOnlyQuantConfig(block_size=32, bits=4))
    quantizer.process()
    assert "Gemm" in [n.op_type for n in quantizer.model.model.graph.node]  # the reason lm_head_as_matmul exists


def test_lm_head_rewrite_keeps_the_logits():
    model = tied_head_graph()
    x = np.random.default_rng(1).standard_normal((3, HIDDEN)).astype(np.float32)
    before = run(model, {"ids": np.arange(3), "x": x})[1]
    assert lm_head_as_matmul(model) == "table"
    after = run(model, {"ids": np.arange(3), "x": x})[1]
    np.testing.assert_allclose(after, before, rtol=1e-5, atol=1e-5)


def test_unsupported_bit_width_is_an_export_error():
    with pytest.raises(ExportError, match="expected 4 or 8 bits, found 3"):
        quantize_weights(tied_head_graph(), 3)


def sibling_graph() -> onnx.ModelProto:
    """q/k/v-like siblings: three MatMuls of one activation, widths 64, 32, 32."""
    rng = np.random.default_rng(2)
    names = {"q": 64, "k": 32, "v": 32}
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", f"w_{n}"], [n], name=f"proj_{n}") for n in names],
        "siblings", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, HIDDEN])],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, [None, w]) for n, w in names.items()],
        [numpy_helper.from_array(rng.standard_normal((HIDDEN, w)).astype(np.float32), f"w_{n}") for n, w in names.items()])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18), helper.make_opsetid("com.microsoft", 1)])


def test_packing_siblings_gives_the_same_numbers_with_fewer_matmuls():
    x = np.random.default_rng(3).standard_normal((5, HIDDEN)).astype(np.float32)
    separate, packed = sibling_graph(), sibling_graph()
    assert quantize_weights(separate, 4, pack_siblings=False)["nodes"] == 3
    recipe = quantize_weights(packed, 4)
    assert recipe["nodes"] == 1 and recipe["packed_siblings"] == 2
    assert [n.op_type for n in packed.graph.node] == ["MatMulNBits", "Split"]
    for a, b in zip(run(separate, {"x": x}), run(packed, {"x": x})):
        np.testing.assert_array_equal(a, b)  # blocks run along K per column: the same bytes, the same products
