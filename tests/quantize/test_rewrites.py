"""The exact fp32 rewrites a precision pass applies first (quantize/rewrites.py): each computes what
the graph computed, in the spelling onnxruntime runs faster, and leaves other shapes of graph alone."""

from __future__ import annotations

from collections import Counter

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from rtvla_edge.quantize.rewrites import reciprocal_sqrt_as_div, unpack_split_matmuls

RNG = np.random.default_rng(0)


def model_of(nodes, inputs, outputs, initializers) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "g", inputs, outputs, initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    return model


def run(model: onnx.ModelProto, feed: dict) -> list[np.ndarray]:
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, feed)


def packed_swiglu(split_axis: int = 2, bias: bool = True) -> onnx.ModelProto:
    """x (1, 5, 8) -> MatMul (8 -> 12) [+ b] -> Split(num_outputs=2) -> silu(a) * b."""
    weight = numpy_helper.from_array(RNG.standard_normal((8, 12)).astype(np.float32), "w")
    inits = [weight]
    nodes = [helper.make_node("MatMul", ["x", "w"], ["product"], name="fc1")]
    packed = "product"
    if bias:
        inits.append(numpy_helper.from_array(RNG.standard_normal(12).astype(np.float32), "b"))
        nodes.append(helper.make_node("Add", ["product", "b"], ["biased"], name="fc1_bias"))
        packed = "biased"
    halves = 6 if split_axis == 2 else 5
    nodes += [helper.make_node("Split", [packed], ["gate", "up"], axis=split_axis, num_outputs=2, name="split"),
              helper.make_node("Sigmoid", ["gate"], ["sig"]), helper.make_node("Mul", ["gate", "sig"], ["silu"]),
              helper.make_node("Mul", ["silu", "up"], ["y"])]
    out_shape = [1, 5, halves] if split_axis == 2 else None
    return model_of(nodes, [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 10 if split_axis == 1 else 5, 8])],
                    [helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)], inits)


def test_a_split_matmul_becomes_one_matmul_per_part_with_the_same_numbers():
    for bias in (True, False):
        model = packed_swiglu(bias=bias)
        x = {"x": RNG.standard_normal((1, 5, 8)).astype(np.float32)}
        before = run(model, x)[0]
        assert unpack_split_matmuls(model) == 1
        ops = Counter(n.op_type for n in model.graph.node)
        assert ops["Split"] == 0 and ops["MatMul"] == 2 and ops["Add"] == (2 if bias else 0)
        assert {t.name for t in model.graph.initializer}.isdisjoint({"w", "b"})  # the packed weights are gone
        np.testing.assert_allclose(run(model, x)[0], before, rtol=1e-6, atol=1e-6)


def test_a_split_along_another_axis_is_left_alone():
    model = packed_swiglu(split_axis=1)
    x = {"x": RNG.standard_normal((1, 10, 8)).astype(np.float32)}
    before = run(model, x)[0]
    assert unpack_split_matmuls(model) == 0
    assert Counter(n.op_type for n in model.graph.node)["Split"] == 1
    np.testing.assert_array_equal(run(model, x)[0], before)


def test_a_product_read_by_more_than_the_split_is_left_alone():
    model = packed_swiglu(bias=False)
    model.graph.node.append(helper.make_node("Identity", ["product"], ["also"]))
    model.graph.output.append(helper.make_tensor_value_info("also", TensorProto.FLOAT, [1, 5, 12]))
    assert unpack_split_matmuls(model) == 0


def test_reciprocal_sqrt_becomes_a_division():
    nodes = [helper.make_node("Sqrt", ["v"], ["root"]), helper.make_node("Reciprocal", ["root"], ["inverse"]),
             helper.make_node("Mul", ["x", "inverse"], ["y"])]
    model = model_of(nodes, [helper.make_tensor_value_info(n, TensorProto.FLOAT, [4]) for n in "xv"],
                     [helper.make_tensor_value_info("y", TensorProto.FLOAT, [4])], [])
    feed = {"x": RNG.standard_normal(4).astype(np.float32), "v": RNG.uniform(0.5, 2, 4).astype(np.float32)}
    before = run(model, feed)[0]
    assert reciprocal_sqrt_as_div(model) == 1
    assert [n.op_type for n in model.graph.node] == ["Sqrt", "Div"]
    np.testing.assert_allclose(run(model, feed)[0], before, rtol=1e-6)
