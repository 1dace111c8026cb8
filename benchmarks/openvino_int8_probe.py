"""Where OpenVINO's extra int8 error on the QDQ driving graph came from: variants of the every-node
int8 graph (no node kept fp32), each run on onnxruntime's CPU provider and on OpenVINO at the f32
hint, path error against onnxruntime fp32 on the same feeds (frame 0, and the max over the frames).

    python benchmarks/openvino_int8_probe.py [--bundle DIR] [--frames 4]

Rows, each testing one explanation:
  the prepared fp32 graph       what the recipe quantizes, before any int8 (patch RoPE fused)
  8-bit / 7-bit weights         saturation of u8 x s8 pairs (AVX2's int16 sums): 7-bit cannot saturate
  s8 activations                u8-specific handling
  per-tensor weights            per-channel scales collapsed (the row shows the cost of that)
  every MatMul's output exposed a requantization fused into a MatMul (an exposed output cannot fuse)
and, below them, one com.microsoft.RotaryEmbedding node alone, with onnxruntime's (1,) position
offset and with per-token ids, on both runtimes: the cause found (exporters/passes.py). Before the
pass fed per-token ids, the prepared fp32 row already carried OpenVINO's whole excess.
The figures go to benchmarks/results/openvino_int8_probe-<int8 path>.txt.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from _bundle import default_bundle, progress
from _stamp import format_stamp, stamp
from rtvla_edge.quantize.calibration import calibration_feeds
from rtvla_edge.quantize.driving import (_Feeds, activation_products, preprocessing_advice_dropped,
                                         prepare_fp32)
from rtvla_edge.quantize.qdq_units import QUANTIZED_OP_TYPES
from rtvla_edge.runtime.cpu import cpu_int8_support

VARIANTS = {  # label: (activation type, per-channel weights, reduce_range: 7-bit weights, expose MatMul outputs)
    "8-bit weights (the landed recipe, every node int8)": ("QUInt8", True, False, False),
    "7-bit weights": ("QUInt8", True, True, False),
    "s8 activations": ("QInt8", True, False, False),
    "per-tensor weights": ("QUInt8", False, False, False),
    "every MatMul's output exposed": ("QUInt8", True, False, True),
}


def quantize(prepared: Path, out: Path, calibration, activations: str, per_channel: bool, reduce_range: bool,
             expose: bool) -> Path:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    with preprocessing_advice_dropped():
        quantize_static(str(prepared), str(out), _Feeds(calibration), quant_format=QuantFormat.QDQ,
                        activation_type=getattr(QuantType, activations), weight_type=QuantType.QInt8,
                        per_channel=per_channel, reduce_range=reduce_range,
                        op_types_to_quantize=list(QUANTIZED_OP_TYPES), calibrate_method=CalibrationMethod.MinMax,
                        nodes_to_exclude=activation_products(onnx.load(prepared)),
                        extra_options={"OpTypesToExcludeOutputQuantization": list(QUANTIZED_OP_TYPES)})
    if expose:
        model = onnx.load(out)
        model.graph.output.extend(onnx.helper.make_empty_tensor_value_info(n.output[0])
                                  for n in model.graph.node if n.op_type == "MatMul")
        onnx.save(model, out, save_as_external_data=True, all_tensors_to_one_file=True, location=out.stem + ".weights")
    return out


def onnxruntime_paths(path: Path, feeds, threads: int) -> list[np.ndarray]:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return [session.run(["path"], feed)[0] for feed in feeds]


def openvino_paths(path: Path, feeds, threads: int) -> list[np.ndarray]:
    import openvino

    compiled = openvino.Core().compile_model(str(path), "CPU", {
        "INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": str(threads), "PERFORMANCE_HINT": "LATENCY"})
    request = compiled.create_infer_request()
    return [request.infer(feed)[compiled.output("path")] for feed in feeds]


def rotary_node_check() -> list[str]:
    """One RotaryEmbedding (interleaved, as the pass writes it) on random q, both runtimes: max |difference|."""
    import openvino
    from onnx import TensorProto, helper, numpy_helper

    batch, heads, seq, dim = 2, 2, 5, 8
    rng = np.random.default_rng(0)
    cos, sin = (rng.uniform(-1, 1, (seq, dim // 2)).astype(np.float32) for _ in range(2))
    x = rng.standard_normal((batch, heads, seq, dim)).astype(np.float32)
    lines = []
    for label, positions in (("(1,) start offset (the pass before)", np.zeros(1, np.int64)),
                             ("(B, S) per-token ids (the pass now)", np.tile(np.arange(seq, dtype=np.int64), (batch, 1)))):
        graph = helper.make_graph(
            [helper.make_node("RotaryEmbedding", ["x", "p", "c", "s"], ["y"], domain="com.microsoft", interleaved=1)],
            "rotary", [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(x.shape))],
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
            [numpy_helper.from_array(positions, "p"), numpy_helper.from_array(cos, "c"), numpy_helper.from_array(sin, "s")])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18), helper.make_opsetid("com.microsoft", 1)])
        ours = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
        core = openvino.Core()
        compiled = core.compile_model(core.read_model(model.SerializeToString(), b""), "CPU",
                                      {"INFERENCE_PRECISION_HINT": "f32"})
        theirs = compiled.create_infer_request().infer({"x": x})[compiled.output(0)]
        lines.append(f"RotaryEmbedding, position_ids {label:<38} | max |OpenVINO - onnxruntime| = "
                     f"{float(np.abs(theirs - ours).max()):.2e} (|y| max {float(np.abs(ours).max()):.2f})")
    return lines


def errors(found: list[np.ndarray], reference: list[np.ndarray]) -> dict:
    per_frame = [float(np.abs(a - b).max()) for a, b in zip(found, reference)]
    return {"frame_0_m": per_frame[0], "max_m": max(per_frame), "per_frame_m": per_frame}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="fp32 bundle (default: the cached rtvla-small bundle)")
    parser.add_argument("--frames", type=int, default=4, help="reference frames (seeds 0..N-1)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    import openvino

    bundle = Path(args.bundle or default_bundle())
    manifest = json.loads((bundle / "manifest.json").read_text())
    calibration = calibration_feeds(manifest, images_dir=None, samples=8)
    feeds = calibration_feeds(manifest, images_dir=None, samples=args.frames, seed=0)
    reference = onnxruntime_paths(bundle / "driving.onnx", feeds, args.threads)
    rows = {"fp32 graph": {"onnxruntime": errors(reference, reference),
                           "openvino": errors(openvino_paths(bundle / "driving.onnx", feeds, args.threads), reference)}}
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        prepare_fp32(bundle / "driving.onnx", prepared)
        rows["the prepared fp32 graph (patch RoPE fused)"] = {
            "onnxruntime": errors(onnxruntime_paths(prepared, feeds, args.threads), reference),
            "openvino": errors(openvino_paths(prepared, feeds, args.threads), reference)}
        for i, (label, options) in enumerate(VARIANTS.items()):
            progress(label)
            graph = quantize(prepared, Path(tmp) / f"variant{i}.onnx", calibration, *options)
            rows[label] = {"onnxruntime": errors(onnxruntime_paths(graph, feeds, args.threads), reference),
                           "openvino": errors(openvino_paths(graph, feeds, args.threads), reference)}
    int8_path = cpu_int8_support()["int8_fast_path"]
    record = {"stamp": stamp(threads=args.threads, providers=["CPUExecutionProvider", "OpenVINO CPU"],
                             precision="int8 QDQ", int8_path=int8_path, openvino=openvino.__version__),
              "bundle": str(bundle), "rows": rows}
    lines = [format_stamp(record["stamp"]), "",
             f"path error vs onnxruntime fp32 (m), {args.frames} frames | onnxruntime: frame 0, max | OpenVINO f32 hint: "
             "frame 0, max | OpenVINO per frame"]
    for label, row in rows.items():
        ours, theirs = row["onnxruntime"], row["openvino"]
        lines.append(f"{label:<52} | {ours['frame_0_m']:.4f} {ours['max_m']:.4f} | {theirs['frame_0_m']:.4f} "
                     f"{theirs['max_m']:.4f} | {' '.join(f'{e:.4f}' for e in theirs['per_frame_m'])}")
    record["rotary_node"] = rotary_node_check()
    lines += ["", *record["rotary_node"]]
    text = "\n".join(lines)
    print(text)
    (Path(__file__).parent / "results" / f"openvino_int8_probe-{int8_path}.txt").write_text(text + "\n")


if __name__ == "__main__":
    main()
