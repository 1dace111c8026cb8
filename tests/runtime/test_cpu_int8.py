"""int8 weights against the CPU's kernels (runtime/cpu.py): the model of where onnxruntime's U8S8
GEMMs saturate is checked against the kernels of the CPU the suite runs on, and an int8 graph whose
8-bit weights this CPU would saturate is refused wherever a bundle's graph opens; `--int8-weights`
chooses the range, and refuses 8bit where it could not be gated."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import onnxruntime as ort
import pytest
from click.testing import CliRunner
from onnx import TensorProto, helper, numpy_helper

from rtvla_edge.cli import EXIT_ERROR, EXIT_USAGE, main
from rtvla_edge.core.errors import PrecisionError
from rtvla_edge.quantize.language import quantize_weights
from rtvla_edge.quantize.precision import int8_reduce_range
from rtvla_edge.runtime import cpu
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.manifest import open_bundle

AVX2_ONLY = frozenset({"sse4_2", "avx", "avx2", "fma", "f16c"})  # the AMD EPYC (Zen 3) this project meets
VNNI = AVX2_ONLY | {"avx512f", "avx512_vnni"}


def as_cpu(monkeypatch, flags) -> None:
    monkeypatch.setattr(cpu, "cpu_flags", lambda: frozenset(flags))


def u8s8_error(weights_low: int, weights_high: int) -> int:
    """Largest |exact - onnxruntime| of a U8S8 MatMulInteger over random operands, weights in [low, high)."""
    m, k, n = 8, 256, 64
    graph = helper.make_graph(
        [helper.make_node("MatMulInteger", ["a", "b"], ["y"])], "u8s8",
        [helper.make_tensor_value_info("a", TensorProto.UINT8, [m, k]),
         helper.make_tensor_value_info("b", TensorProto.INT8, [k, n])],
        [helper.make_tensor_value_info("y", TensorProto.INT32, [m, n])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (m, k), dtype=np.uint8)
    b = rng.integers(weights_low, weights_high, (k, n), dtype=np.int8)
    exact = a.astype(np.int64) @ b.astype(np.int64)
    return int(np.abs(exact - session.run(None, {"a": a, "b": b})[0]).max())


def test_the_cpu_model_says_where_this_machines_u8s8_kernels_saturate():
    """On the AVX2 EPYC 8-bit weights came out 12% off; where VNNI or AMX accumulate in int32 they
    must be exact. Either way the model must agree with the kernels it runs on, and 7-bit weights
    are exact everywhere."""
    here = cpu.cpu_int8_support()
    if here["int8_fast_path"] == "none":
        pytest.skip("no x86 int8 path on this CPU: onnxruntime runs MatMulInteger in plain code")
    assert u8s8_error(-64, 64) == 0
    assert (u8s8_error(-128, 128) > 0) == cpu.saturates_8bit_weights(here), here


@pytest.mark.parametrize("bits", [8, 4])
def test_matmulnbits_int8_compute_needs_no_guard_on_any_cpu(bits):
    """The decoder's kernels (accuracy_level 4: activations quantized to int8 per block) against the
    same quantized weights computed in fp32 (accuracy_level 0): only the activations' rounding apart
    (0.5% for 8-bit on the AVX2 EPYC), not a saturated sum (12% for U8S8 there)."""
    rng = np.random.default_rng(0)
    k, n = 512, 256
    x = (rng.standard_normal((4, k)) * 3).astype(np.float32)
    weights = rng.standard_normal((k, n)).astype(np.float32)
    outputs = {}
    for level in (0, 4):
        graph = helper.make_graph(
            [helper.make_node("MatMul", ["x", "w"], ["y"], name="matmul")], "nbits",
            [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4, k])],
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, [4, n])],
            initializer=[numpy_helper.from_array(weights, "w")])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        model.ir_version = 9
        quantize_weights(model, bits, accuracy_level=level, pack_siblings=False)
        assert [node.op_type for node in model.graph.node] == ["MatMulNBits"]
        session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
        outputs[level] = session.run(None, {"x": x})[0]
    error = np.abs(outputs[4] - outputs[0]).max() / np.abs(outputs[0]).max()
    assert error <= 0.02


@pytest.fixture(scope="module")
def int8_bundle(tiny_ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "tiny-int8"
    result = CliRunner().invoke(main, ["export", str(tiny_ckpt), "-o", str(out), "--precision", "int8",
                                       "--int8-weights", "7bit", "--samples", "2", "--calibration-samples", "4",
                                       "--no-trained-judge"])
    assert result.exit_code == 0, result.output
    return open_bundle(out)


def with_weight_range(bundle, reduce_range: bool):
    """The opened bundle as if its driving graph had been quantized with `reduce_range` (the guard
    reads the manifest's recipe; a rewritten manifest.json would fail the bundle's binding first)."""
    manifest = copy.deepcopy(bundle.manifest)
    recipe = manifest["graphs"]["driving"]["recipe"]
    recipe["reduce_range"], recipe["cpu"] = reduce_range, {**recipe["cpu"], "int8_fast_path": "amx"}
    return dataclasses.replace(bundle, manifest=manifest)


def test_the_recipe_records_the_weight_range_asked_for(int8_bundle):
    recipe = int8_bundle.manifest["graphs"]["driving"]["recipe"]
    assert recipe["reduce_range"] is True and "7-bit range" in recipe["weights"]


def test_an_8bit_weight_graph_is_refused_where_the_kernels_would_saturate_it(int8_bundle, monkeypatch):
    as_cpu(monkeypatch, AVX2_ONLY)
    with pytest.raises(PrecisionError) as raised:
        DrivingRunner(with_weight_range(int8_bundle, False), warmup=0)
    assert str(raised.value) == (
        f"bundle {int8_bundle.root}: graph 'driving' is int8 with 8-bit weights (quantized where the int8 path is "
        f"amx), but this CPU's int8 path is avx2: its onnxruntime kernels sum u8 x s8 pairs in a saturating int16 "
        f"that 8-bit weights overflow, so the graph's outputs would be wrong; expected a graph with 7-bit weights "
        f"here (rtvla-edge quantize FP32_BUNDLE -o OUT --precision int8 --int8-weights 7bit --ckpt CKPT, on any CPU)")


def test_the_same_graph_runs_where_the_kernels_accumulate_in_int32_and_7bit_runs_everywhere(int8_bundle, monkeypatch):
    frame, target = np.zeros((112, 224, 3), np.uint8), [[10.0, 0.0], [30.0, 0.0]]
    as_cpu(monkeypatch, VNNI)
    DrivingRunner(with_weight_range(int8_bundle, False), warmup=0).step(frame, 5.0, target)
    as_cpu(monkeypatch, AVX2_ONLY)
    DrivingRunner(int8_bundle, warmup=0).step(frame, 5.0, target)


def test_an_fp32_bundle_is_not_the_guards_business(tiny_bundle, monkeypatch):
    as_cpu(monkeypatch, set())
    DrivingRunner(tiny_bundle, warmup=0)


def test_int8_weights_choice_per_cpu(monkeypatch):
    as_cpu(monkeypatch, AVX2_ONLY)
    assert int8_reduce_range("auto") is True and int8_reduce_range("7bit") is True
    with pytest.raises(PrecisionError) as raised:
        int8_reduce_range("8bit")
    assert str(raised.value) == (
        "int8 weights 8bit: this CPU's int8 path is avx2, whose onnxruntime kernels saturate 8-bit weights, so such "
        "a graph can be neither gated nor run here; expected 7bit or auto here, or derive 8bit on a CPU with VNNI "
        "or AMX")
    with pytest.raises(PrecisionError, match=r"^unknown int8 weights '6bit': expected one of auto, 7bit, 8bit$"):
        int8_reduce_range("6bit")
    as_cpu(monkeypatch, VNNI)
    assert int8_reduce_range("auto") is False and int8_reduce_range("8bit") is False


def test_8bit_on_a_saturating_cpu_is_refused_before_any_work(tiny_bundle, tiny_ckpt, tmp_path, monkeypatch):
    as_cpu(monkeypatch, AVX2_ONLY)
    for args in (["export", str(tiny_ckpt)], ["quantize", str(tiny_bundle), "--ckpt", str(tiny_ckpt)]):
        result = CliRunner().invoke(main, [*args, "-o", str(tmp_path / "x"), "--precision", "int8",
                                           "--int8-weights", "8bit"])
        assert result.exit_code == EXIT_ERROR, result.output
        assert result.stderr.startswith("error: int8 weights 8bit: this CPU's int8 path is avx2")
        assert list(tmp_path.iterdir()) == []
    result = CliRunner().invoke(main, ["export", str(tiny_ckpt), "-o", str(tmp_path / "x"), "--int8-weights", "7bit"])
    assert result.exit_code == EXIT_USAGE and "--int8-weights apply to a reduced precision" in result.stderr
