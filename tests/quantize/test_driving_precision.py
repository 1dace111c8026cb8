"""The driving graph's reduced precision on the tiny bundle: int8 QDQ with its sensitivity sweep,
fp16 with norms/softmax/residual sums kept fp32, and calibration feeds (issue 11).

The tiny student is a random init: its figures say the passes compute what the fp32 graph does
within a stated tolerance, not how a trained model fares.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest

from rtvla_edge.core.errors import CalibrationError, InputError
from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.quantize.calibration import CALIBRATION_SEED, calibration_feeds, calibration_source
from rtvla_edge.quantize.driving import (BUDGET_SHARE, driving_errors, preprocessing_advice_dropped,
                                        quantize_driving_int8)
from rtvla_edge.quantize.fp16 import convert_fp16
from rtvla_edge.runtime.cpu import cpu_int8_support, saturates_8bit_weights
from rtvla_edge.runtime.preprocess import Preprocessor

OUTPUTS = ("path", "speed_waypoints", "visual_tokens")
TINY_INT8_PATH_TOLERANCE_M = 0.02  # measured 0.004 m on the tiny random init (8 calibration frames)
TINY_FP16_PATH_TOLERANCE_M = 1e-3  # measured 1.2e-4 m


@pytest.fixture(scope="module")
def manifest(tiny_bundle) -> dict:
    return json.loads((tiny_bundle / "manifest.json").read_text())


@pytest.fixture(scope="module")
def reference(manifest) -> list[dict]:
    """Parity's seeds (0..3), disjoint from the calibration seed."""
    return calibration_feeds(manifest, images_dir=None, samples=4, seed=0)


@pytest.fixture(scope="module")
def int8(tiny_bundle, manifest, reference, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("int8") / "driving.onnx"
    calibration = calibration_feeds(manifest, images_dir=None, samples=8)
    return out, quantize_driving_int8(tiny_bundle / "driving.onnx", out, calibration, reference_feeds=reference)


def run(path: Path, feeds: list[dict]) -> list[dict]:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return [dict(zip(OUTPUTS, session.run(list(OUTPUTS), feed))) for feed in feeds]


def dequantized_readers(model: onnx.ModelProto) -> set[str]:
    dequantized = {n.output[0] for n in model.graph.node if n.op_type == "DequantizeLinear"}
    return {n.name for n in model.graph.node if any(i in dequantized for i in n.input)}


# --- int8 ---------------------------------------------------------------------------------------
def test_int8_graph_is_u8s8_qdq_that_onnxruntime_runs_as_integer_kernels(int8, tmp_path):
    path, recipe = int8
    model = onnx.load(path)
    ops = Counter(n.op_type for n in model.graph.node)
    assert ops["QuantizeLinear"] > 0 and ops["DequantizeLinear"] > 0
    initializers = {t.name: t for t in model.graph.initializer}
    weights = [initializers[n.input[0]] for n in model.graph.node
               if n.op_type == "DequantizeLinear" and n.input[0] in initializers
               and initializers[n.input[0]].data_type == onnx.TensorProto.INT8]
    assert weights, "no int8 weights"
    activation_zero_points = [initializers[n.input[2]] for n in model.graph.node
                              if n.op_type == "QuantizeLinear"]
    assert activation_zero_points and all(z.data_type == onnx.TensorProto.UINT8 for z in activation_zero_points)
    per_channel = [n for n in model.graph.node if n.op_type == "DequantizeLinear" and n.input[0] in initializers
                   and onnx.numpy_helper.to_array(initializers[n.input[1]]).size > 1]
    assert per_channel, "weights are not per channel"

    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    fused = Counter(n.op_type for n in onnx.load(tmp_path / "optimized.onnx").graph.node)
    assert fused["MatMulIntegerToFloat"] + fused["QGemm"] == recipe["nodes_int8"], fused  # each an integer kernel
    with_bias = [n for n in model.graph.node if n.op_type == "MatMulIntegerToFloat" and len(n.input) == 7]
    assert recipe["bias_fused_matmuls"] == len(with_bias) > 0
    assert recipe["per_channel"] and recipe["activations"].startswith("uint8") and recipe["weights"].startswith("int8")


def test_int8_path_stays_within_tolerance_and_the_recipe_reports_what_the_file_computes(int8, tiny_bundle, reference):
    path, recipe = int8
    measured = driving_errors(run(tiny_bundle / "driving.onnx", reference), run(path, reference))
    assert measured["path_max_m"] <= TINY_INT8_PATH_TOLERANCE_M
    assert measured["speed_max_m"] <= TINY_INT8_PATH_TOLERANCE_M
    assert measured["visual_cosine_min"] >= 0.99
    for key in ("path_max_m", "path_p99_m", "speed_max_m", "visual_cosine_min"):
        assert recipe["errors"][key] == pytest.approx(measured[key], rel=1e-3, abs=1e-6), key
    assert recipe["errors"]["path_p99_m"] <= recipe["errors"]["path_max_m"]
    assert recipe["reference_samples"] == len(reference)
    # Within the default budget with every node int8: nothing to keep, so no sweep ran, and it says so.
    assert recipe["errors"]["path_max_m"] <= recipe["max_path_error_m"] and recipe["kept_fp32"] == []
    assert recipe["sensitivity"]["skipped"].startswith("every node int8 uses ")
    assert recipe["sensitivity"]["skipped"].endswith("no node needs keeping fp32, so no node was swept")
    json.dumps(recipe)  # the manifest stores it


def test_a_tight_budget_keeps_the_most_sensitive_nodes_fp32_and_records_them(int8, tiny_bundle, manifest,
                                                                           reference, tmp_path):
    _, loose = int8
    budget = loose["errors"]["path_max_m"] / 3
    out = tmp_path / "driving.onnx"
    calibration = calibration_feeds(manifest, images_dir=None, samples=8)
    recipe = quantize_driving_int8(tiny_bundle / "driving.onnx", out, calibration, reference_feeds=reference,
                                   max_path_error_m=budget)
    kept = [k["node"] for k in recipe["kept_fp32"]]
    assert kept, "a budget below the all-int8 error must keep some node fp32"
    figures = recipe["sensitivity"]["nodes"]  # nodes measured alone, in the order the search ranked them
    assert kept == list(figures)[:len(kept)]  # the first ranked (quantize/sensitivity.py ranks them)
    assert all(k["why"] and k["budget_share"] == pytest.approx(figures[k["node"]], abs=1e-6)
               for k in recipe["kept_fp32"])
    grouped = [name for group in recipe["sensitivity"]["groups"] for name in group["nodes"]]
    assert not set(grouped) & set(figures)
    counted = recipe["sensitivity"]["evaluations"]
    assert counted["groups_alone"] >= len(figures) and counted["whole_graph"] >= 1
    assert not set(kept) & dequantized_readers(onnx.load(out)), "a kept node still reads int8"
    measured = driving_errors(run(tiny_bundle / "driving.onnx", reference), run(out, reference))
    assert measured["path_max_m"] <= budget
    assert recipe["nodes_int8"] == len(figures) + len(grouped) - len(kept)  # every candidate accounted for


def test_the_budget_is_every_driving_gate_bound_not_the_path_alone(int8, tiny_bundle, manifest, reference, tmp_path):
    """A graph within its path bound but over a speed-waypoint bound is swept too: the gate would refuse it."""
    _, loose = int8
    limits = {"path_max_m": 10.0, "speed_p99_m": loose["errors"]["speed_p99_m"] / 3,
              "visual_cosine_min": 0.5, "latents_cosine_min": 0.99}  # a resampler bound: not this pass's
    calibration = calibration_feeds(manifest, images_dir=None, samples=8)
    recipe = quantize_driving_int8(tiny_bundle / "driving.onnx", tmp_path / "driving.onnx", calibration,
                                   reference_feeds=reference, limits=limits)
    assert recipe["budget"] == {"path_max_m": 10.0, "speed_p99_m": limits["speed_p99_m"], "visual_cosine_min": 0.5}
    assert recipe["kept_fp32"], "a speed bound below the all-int8 figure must keep some node fp32"
    assert recipe["errors"]["speed_p99_m"] <= BUDGET_SHARE * limits["speed_p99_m"]


def test_bad_arguments_are_typed_errors_and_write_nothing(tiny_bundle, reference, tmp_path):
    out = tmp_path / "driving.onnx"
    with pytest.raises(InputError, match=r"calibration: expected at least one feed, found none"):
        quantize_driving_int8(tiny_bundle / "driving.onnx", out, [], reference_feeds=reference)
    with pytest.raises(InputError, match=r"max_path_error_m: expected a positive number of metres, found -1"):
        quantize_driving_int8(tiny_bundle / "driving.onnx", out, reference, reference_feeds=reference,
                              max_path_error_m=-1)
    with pytest.raises(InputError, match=r"^visual_cosine_min: expected a cosine between 0 and 1, found 1.5$"):
        quantize_driving_int8(tiny_bundle / "driving.onnx", out, reference, reference_feeds=reference,
                              limits={"visual_cosine_min": 1.5})
    with pytest.raises(InputError, match=r"reference_feeds: expected at least one feed"):
        quantize_driving_int8(tiny_bundle / "driving.onnx", out, reference, reference_feeds=[])
    assert list(tmp_path.iterdir()) == []


def test_cpu_detection_names_the_int8_path_each_cpu_kind_gets():
    epyc_avx2 = {"sse4_2", "avx", "avx2", "fma", "f16c"}
    assert cpu_int8_support(epyc_avx2)["int8_fast_path"] == "avx2"
    assert cpu_int8_support(epyc_avx2 | {"avx512f", "avx512_vnni"})["int8_fast_path"] == "vnni"
    sapphire = epyc_avx2 | {"avx512f", "avx512_vnni", "avx_vnni", "amx_int8", "amx_bf16", "amx_tile"}
    amx = cpu_int8_support(sapphire)
    assert amx["int8_fast_path"] == "amx" and amx["amx_bf16"] and amx["avx512_vnni"]
    assert cpu_int8_support(set())["int8_fast_path"] == "none"
    assert saturates_8bit_weights(cpu_int8_support(epyc_avx2)) and not saturates_8bit_weights(amx)


def test_reduce_range_keeps_int8_weights_in_7_bits_for_cpus_without_vnni(tiny_bundle, manifest, reference, tmp_path):
    out = tmp_path / "driving.onnx"
    calibration = calibration_feeds(manifest, images_dir=None, samples=4)
    recipe = quantize_driving_int8(tiny_bundle / "driving.onnx", out, calibration, reference_feeds=reference[:2],
                                   reduce_range=True)
    weights = [onnx.numpy_helper.to_array(t) for t in onnx.load(out).graph.initializer
               if t.data_type == onnx.TensorProto.INT8]
    assert weights and max(int(np.abs(w).max()) for w in weights) <= 64
    assert recipe["reduce_range"] and "7-bit" in recipe["weights"]


# --- fp16 ---------------------------------------------------------------------------------------
def test_fp16_keeps_norms_softmax_and_residual_sums_fp32_and_the_path_close(tiny_bundle, reference, tmp_path):
    out = tmp_path / "driving.onnx"
    recipe = convert_fp16(tiny_bundle / "driving.onnx", out)
    model = onnx.load(out)
    fp32 = onnx.load(tiny_bundle / "driving.onnx")
    assert [(i.name, i.type) for i in model.graph.input] == [(i.name, i.type) for i in fp32.graph.input]
    assert [(o.name, o.type) for o in model.graph.output] == [(o.name, o.type) for o in fp32.graph.output]
    halves = [t for t in model.graph.initializer if t.data_type == onnx.TensorProto.FLOAT16]
    assert sum(onnx.numpy_helper.to_array(t).size for t in halves) > 0.9 * sum(
        onnx.numpy_helper.to_array(t).size for t in fp32.graph.initializer if t.data_type == onnx.TensorProto.FLOAT)

    types = fp32_tensor_types(model)
    for node in model.graph.node:
        if node.op_type in ("LayerNormalization", "Softmax", "ReduceMean", "Pow", "Sqrt", "Reciprocal"):
            assert types.get(node.input[0]) == onnx.TensorProto.FLOAT, node.name
    assert recipe["kept_fp32_nodes"]["rms_norm"] > 0 and recipe["kept_fp32_nodes"]["residual_add"] == 8  # 2 + 2 blocks x 2
    measured = driving_errors(run(tiny_bundle / "driving.onnx", reference), run(out, reference))
    assert measured["path_max_m"] <= TINY_FP16_PATH_TOLERANCE_M
    assert measured["visual_cosine_min"] >= 0.9999


def fp32_tensor_types(model: onnx.ModelProto) -> dict[str, int]:
    inferred = onnx.shape_inference.infer_shapes(model)
    values = list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output)
    types = {v.name: v.type.tensor_type.elem_type for v in values}
    types.update({t.name: t.data_type for t in model.graph.initializer})
    return types


def test_fp16_converts_the_decoder_and_resampler_too(tiny_bundle, tmp_path):
    for graph in ("resampler", "decoder"):
        recipe = convert_fp16(tiny_bundle / f"{graph}.onnx", tmp_path / f"{graph}.onnx")
        ort.InferenceSession(str(tmp_path / f"{graph}.onnx"), providers=["CPUExecutionProvider"])
        assert recipe["precision"] == "fp16"


# --- calibration --------------------------------------------------------------------------------
def test_calibration_feeds_are_the_runtime_preprocessing_of_seeded_scenes(manifest):
    feeds = calibration_feeds(manifest, images_dir=None, samples=3, seed=7)
    preprocess = Preprocessor(manifest["model"]["config"]["preprocess"])
    camera = manifest["camera"]
    for i, feed in enumerate(feeds):
        frame = synthetic_frame(7 + i, width=camera["width"], height=camera["height"])
        np.testing.assert_array_equal(feed["image"], preprocess(frame))
        speed, target_points = ego_state(7 + i)
        np.testing.assert_array_equal(feed["speed"], speed.reshape(1, 1))
        np.testing.assert_array_equal(feed["target_points"], target_points[None])
        assert feed["image"].dtype == np.uint8 and feed["image"].shape == (1, 56, 112, 3)
    assert calibration_source(feeds, images_dir=None, seed=7)["sha256"] == calibration_source(
        calibration_feeds(manifest, images_dir=None, samples=3, seed=7), images_dir=None, seed=7)["sha256"]
    default = calibration_source(calibration_feeds(manifest, images_dir=None, samples=3), images_dir=None)
    assert default["seed"] == CALIBRATION_SEED and default["sha256"] != calibration_source(feeds, images_dir=None)["sha256"]


def write_frames(folder: Path, count: int) -> list[np.ndarray]:
    folder.mkdir(exist_ok=True)
    frames = [np.full((64, 128, 3), 40 * (i + 1), np.uint8) for i in range(count)]
    for i, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"frame{i:02d}.png"), frame)
    return frames


def test_calibration_from_a_folder_uses_its_frames_in_name_order(manifest, tmp_path):
    frames = write_frames(tmp_path / "frames", 4)
    feeds = calibration_feeds(manifest, images_dir=tmp_path / "frames", samples=3)
    preprocess = Preprocessor(manifest["model"]["config"]["preprocess"])
    for feed, frame in zip(feeds, frames):
        np.testing.assert_array_equal(feed["image"], preprocess(frame))
    assert calibration_source(feeds, images_dir=tmp_path / "frames")["kind"] == "image-folder"


def test_a_folder_with_no_readable_image_is_a_calibration_error(manifest, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "notes.txt").write_text("not an image")
    with pytest.raises(CalibrationError, match=r"^--calibrate-images .*frames: expected readable images "
                                               r"\(\.png, .*\), found none$"):
        calibration_feeds(manifest, images_dir=folder, samples=2)
    (folder / "broken.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(CalibrationError, match=r"found none; unreadable: broken\.png$"):
        calibration_feeds(manifest, images_dir=folder, samples=2)


def test_a_folder_with_fewer_frames_than_samples_is_a_calibration_error_not_a_synthetic_fallback(manifest, tmp_path):
    write_frames(tmp_path / "frames", 2)
    with pytest.raises(CalibrationError, match=r"expected at least 5 readable images for 5 calibration samples, "
                                               r"found 2 \(lower --calibration-samples or add frames\)$"):
        calibration_feeds(manifest, images_dir=tmp_path / "frames", samples=5)
    with pytest.raises(CalibrationError, match=r"expected a folder of images, found nothing$"):
        calibration_feeds(manifest, images_dir=tmp_path / "missing", samples=1)


def test_bad_calibration_arguments_are_input_errors(manifest):
    with pytest.raises(InputError, match=r"calibration samples: expected an integer >= 1, found 0"):
        calibration_feeds(manifest, images_dir=None, samples=0)
    with pytest.raises(InputError, match=r"calibration source: expected a bundle manifest \(dict\) or a student config, found str"):
        calibration_feeds("rtvla-tiny", images_dir=None, samples=1)


def test_fp16_rms_norm_of_a_large_residual_stream_stays_finite(tmp_path):
    """A trained decoder's residual stream reaches hundreds (SmolLM2: 505): x^2 must not pass
    through fp16 between the norm's fp32 nodes (it did, via the converter's Cast round trips)."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    w = rng.normal(size=(16, 16)).astype(np.float32)
    nodes = [
        helper.make_node("Pow", ["x", "two"], ["sq"], name="pow"),
        helper.make_node("ReduceMean", ["sq", "axes"], ["mean"], name="mean", keepdims=1),
        helper.make_node("Add", ["mean", "eps"], ["var"], name="add_eps"),
        helper.make_node("Sqrt", ["var"], ["std"], name="sqrt"),
        helper.make_node("Reciprocal", ["std"], ["inv"], name="rsqrt"),
        helper.make_node("Mul", ["x", "inv"], ["normed"], name="normalise"),
        helper.make_node("Mul", ["normed", "gain"], ["scaled"], name="gain"),
        helper.make_node("MatMul", ["scaled", "w"], ["y"], name="project"),
    ]
    initializers = [numpy_helper.from_array(np.array(2.0, np.float32), "two"),
                    numpy_helper.from_array(np.array([-1], np.int64), "axes"),
                    numpy_helper.from_array(np.array(1e-6, np.float32), "eps"),
                    numpy_helper.from_array(np.ones(16, np.float32), "gain"), numpy_helper.from_array(w, "w")]
    graph = helper.make_graph(nodes, "rms", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 16])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 16])], initializers)
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), tmp_path / "rms.onnx")
    recipe = convert_fp16(tmp_path / "rms.onnx", tmp_path / "rms16.onnx")
    x = (rng.normal(size=(1, 4, 16)) * 500).astype(np.float32)
    expected = ort.InferenceSession(str(tmp_path / "rms.onnx")).run(None, {"x": x})[0]
    found = ort.InferenceSession(str(tmp_path / "rms16.onnx")).run(None, {"x": x})[0]
    assert np.isfinite(found).all()
    np.testing.assert_allclose(found, expected, rtol=1e-2, atol=1e-2 * np.abs(expected).max())
    assert recipe["kept_fp32_nodes"]["rms_norm"] == 7 and recipe["cast_round_trips_removed"] > 0


def test_onnxruntimes_preprocessing_advice_is_not_passed_to_the_user(tiny_bundle, manifest, reference, tmp_path,
                                                                      caplog):
    # quantize_static logs it twice per call on the root logger; prepare_fp32 is this graph's
    # pre-processing, so a user cannot act on it (quantize/driving.preprocessing_advice_dropped).
    calibration = calibration_feeds(manifest, images_dir=None, samples=2)
    with caplog.at_level(logging.WARNING):
        quantize_driving_int8(tiny_bundle / "driving.onnx", tmp_path / "driving.onnx", calibration,
                              reference_feeds=reference[:1])
        with preprocessing_advice_dropped():
            logging.getLogger("onnxruntime").warning("a warning that matters")
    messages = [record.getMessage() for record in caplog.records]
    assert not [m for m in messages if "pre-processing" in m]
    assert "a warning that matters" in messages  # only the advice is dropped, and only while quantizing
