"""int8 static QDQ of the driving graph, with the layers kept fp32 chosen by a sensitivity sweep.

    driving.onnx (fp32)
      --prepare (RoPE and RMSNorm respelled for onnxruntime's fused kernels, constants folded)--> prepared
      --quantize_static: MinMax ranges on the calibration feeds, QDQ, activations uint8, weights
        int8 per output channel, MatMul/Gemm/Conv outputs left fp32 (see below)--> every node int8
      --sweep: for each quantized node, the prepared graph with ONLY that node int8, run on the
        first reference feeds: its path error in metres against fp32 is its sensitivity
      --keep: nodes back to fp32, most sensitive first, until the whole graph's max path error on
        the reference feeds is within the budget--> out_model

Why U8S8: onnxruntime's fast x86 int8 GEMMs (AVX2, AVX-512 VNNI, AMX) multiply uint8 activations
by int8 weights; S8S8 falls back to a slow path (63 vs 3,000 GOP/s measured on this project's
AMX Xeon). Per-channel weights: one scale per output column costs nothing in the kernel and keeps
a column of small weights from being rounded to zero by a large neighbour.

Why MatMul outputs stay fp32: onnxruntime then fuses DequantizeLinear -> MatMul -> (Add bias)
into one MatMulIntegerToFloat that writes fp32, instead of QLinearMatMul followed by a
DequantizeLinear pass over every output before the fp32 bias, norm or softmax that reads it.

Why only MatMuls with constant weights: an activation x activation product (attention's q.k^T
and softmax.v) has no U8S8 form, since both sides change every run: onnxruntime runs it as U8U8
QLinearMatMul after quantizing the softmax output. Probed on rtvla-small (random init, 2 frames,
a loaded machine): kernel time 264 ms with them int8 vs 257 ms without, and the path moved 0.79 m
vs 0.053 m: uint8 per-tensor softmax probabilities (~1/500 each over 513 keys, one step 1/255)
round to a few levels.

Why a sweep and not a name list: which layers a random-init or a trained model cannot quantize is
a property of its weights and activations, not of their names. Each node's figure is measured with
all other nodes fp32, so figures do not mask each other; keeping nodes back stops at the smallest
prefix of that ranking that meets the budget (checked on the whole graph, since errors add up).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Iterable

import numpy as np
import onnx

from rtvla_edge.errors import ExportError, InputError

QUANTIZED_OP_TYPES = ("MatMul", "Gemm", "Conv")
DEFAULT_MAX_PATH_ERROR_M = 0.05
SWEEP_SAMPLES = 2


def quantize_driving_int8(fp32_model: Path, out_model: Path, calibration: Iterable[dict[str, np.ndarray]], *,
                          reference_feeds: list[dict], max_path_error_m: float | None = None,
                          threads: int = 2, sweep_samples: int = SWEEP_SAMPLES) -> dict:
    """Quantize `fp32_model` to `out_model` (written atomically) and return the recipe."""
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    fp32_model, out_model = Path(fp32_model), Path(out_model)
    budget = DEFAULT_MAX_PATH_ERROR_M if max_path_error_m is None else float(max_path_error_m)
    if not budget > 0:
        raise InputError(f"max_path_error_m: expected a positive number of metres, found {max_path_error_m!r}")
    if not reference_feeds:
        raise InputError("reference_feeds: expected at least one feed to measure the int8 graph on, found none")
    calibration = list(calibration)
    if not calibration:
        raise InputError("calibration: expected at least one feed, found none")
    out_model.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_model.parent, prefix=f".{out_model.name}.") as tmp:
        tmp = Path(tmp)
        started = time.perf_counter()
        prepared_path = tmp / "prepared.onnx"
        prepared_with = prepare_fp32(fp32_model, prepared_path)
        all_int8_path = tmp / "all_int8.onnx"
        quantize_static(
            str(prepared_path), str(all_int8_path), _Feeds(calibration), quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
            op_types_to_quantize=list(QUANTIZED_OP_TYPES), calibrate_method=CalibrationMethod.MinMax,
            calibration_providers=["CPUExecutionProvider"],
            nodes_to_exclude=activation_products(onnx.load(prepared_path)),
            extra_options={"OpTypesToExcludeOutputQuantization": list(QUANTIZED_OP_TYPES)},
        )
        prepared, all_int8 = onnx.load(prepared_path), onnx.load(all_int8_path)
        candidates = quantized_nodes(all_int8)
        evaluate = _Evaluator(onnx.load(fp32_model), reference_feeds, threads)  # against the graph as exported

        sweep_feeds = min(sweep_samples, len(reference_feeds))
        sensitivity = {name: evaluate(quantized_only(prepared, all_int8, {name}), sweep_feeds)
                       for name in candidates}
        ranking = sorted(candidates, key=lambda name: -sensitivity[name]["path_max_m"])
        kept, errors = _smallest_fp32_prefix(ranking, budget,
                                             lambda k: evaluate(quantized_only(prepared, all_int8, set(ranking[k:]))))
        final = quantized_only(prepared, all_int8, set(ranking[kept:]))
        _save_atomically(final, out_model)
        seconds = time.perf_counter() - started

    op_types = {node.name: node.op_type for node in prepared.graph.node}
    kept_nodes = ranking[:kept]
    return {
        "precision": "int8",
        "format": "QDQ (onnxruntime fuses it into MatMulIntegerToFloat / QLinearConv / QGemm)",
        "activations": "uint8 (asymmetric, per tensor)",
        "weights": "int8 (symmetric, per output channel)",
        "per_channel": True,
        "op_types": sorted({op_types[name] for name in ranking[kept:]}),
        "outputs_quantized": False,
        "not_quantized": "activation x activation MatMuls (attention): no U8S8 kernel, see module docstring",
        "calibration_method": "MinMax",
        "calibration_samples": len(calibration),
        "prepared_with": prepared_with,
        "nodes_int8": len(ranking) - kept,
        "kept_fp32": [{
            "node": name, "op_type": op_types[name],
            "why": (f"alone at int8 it moves the path by {sensitivity[name]['path_max_m']:.4g} m (max over "
                    f"{sweep_feeds} reference frames); keeping the {kept} most sensitive nodes fp32 is the "
                    f"smallest such set that meets the {budget:g} m budget"),
            "path_error_m": sensitivity[name]["path_max_m"],
        } for name in kept_nodes],
        "sensitivity": {"measure": "path max error (m) with only this node int8, others fp32",
                        "reference_samples": sweep_feeds,
                        "nodes": {name: round(sensitivity[name]["path_max_m"], 6) for name in ranking}},
        "max_path_error_m": budget,
        "errors": errors,
        "reference_samples": len(reference_feeds),
        "cpu": cpu_int8_support(),
        "onnxruntime": ort.__version__,
        "seconds": round(seconds, 1),
    }


def prepare_fp32(src: Path, dst: Path) -> dict:
    """The fp32 graph as the quantizer should see it, saved to `dst`; -> what was rewritten.

    1. EVA-02's patch RoPE, spelled out by the exporter as 13 slice/concat/multiply passes per q and
       k of every block, becomes onnxruntime's RotaryEmbedding (`exporters.passes.fuse_patch_rope`,
       proven by `export --fuse-rope`'s parity); a graph exported with --fuse-rope has none left.
    2. onnxruntime's basic (provider-independent) optimizations: constant folding turns the
       exporter's weight transposes and shape arithmetic into constants, so MatMul weights are
       initializers the quantizer can quantize per channel.
    3. The RMSNorms' `x * (1 / sqrt(v))` is respelled `x / sqrt(v)`, the form onnxruntime's
       SimplifiedLayerNormFusion matches: each norm then runs as one kernel instead of seven passes.
    Each step is exact up to float rounding; the sweep's errors are measured against the original.
    """
    import onnxruntime as ort

    from rtvla_edge.exporters.passes import fuse_patch_rope

    model = onnx.load(src)
    rope = fuse_patch_rope(model)
    onnx.save(model, dst)
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    options.optimized_model_filepath = str(dst)
    ort.InferenceSession(str(dst), options, providers=["CPUExecutionProvider"])
    model = onnx.load(dst)
    norms = reciprocal_sqrt_as_div(model)
    onnx.save(model, dst)
    return {"patch_rope_fused": rope, "rms_norms_respelled": norms,
            "onnxruntime_level": "basic (constant folding, redundant-node elimination)"}


def activation_products(model: onnx.ModelProto) -> list[str]:
    """MatMuls whose both operands are computed (attention), which stay fp32 (see module docstring).

    (The quantizer's own MatMulConstBOnly option is honoured by its QOperator mode only.)
    """
    constants = {t.name for t in model.graph.initializer}
    return [n.name for n in model.graph.node if n.op_type == "MatMul" and n.input[1] not in constants]


def reciprocal_sqrt_as_div(model: onnx.ModelProto) -> int:
    """Rewrite Mul(x, Reciprocal(Sqrt(v))) as Div(x, Sqrt(v)) in place; -> how many."""
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    producer = {out: node for node in model.graph.node for out in node.output}
    rewritten, dropped = 0, []
    for node in model.graph.node:
        if node.op_type != "Reciprocal" or getattr(producer.get(node.input[0]), "op_type", None) != "Sqrt":
            continue
        readers = consumers.get(node.output[0], [])
        if len(readers) != 1 or readers[0].op_type != "Mul" or list(readers[0].input).count(node.output[0]) != 1:
            continue
        mul = readers[0]
        x = mul.input[1] if mul.input[0] == node.output[0] else mul.input[0]
        mul.op_type = "Div"
        del mul.input[:]
        mul.input.extend([x, node.input[0]])
        dropped.append(node)
        rewritten += 1
    for node in dropped:
        model.graph.node.remove(node)
    return rewritten


def _smallest_fp32_prefix(ranking: list[str], budget: float, errors_with_fp32_prefix) -> tuple[int, dict]:
    """Smallest k such that keeping ranking[:k] fp32 meets the budget (binary search: errors shrink
    as more nodes stay fp32); -> (k, the errors at k). k = len(ranking) is fp32 and always passes."""
    errors = errors_with_fp32_prefix(0)
    if errors["path_max_m"] <= budget:
        return 0, errors
    low, high, best = 1, len(ranking), None  # invariant: prefix `low - 1` fails
    while low < high:
        middle = (low + high) // 2
        found = errors_with_fp32_prefix(middle)
        if found["path_max_m"] <= budget:
            high, best = middle, found
        else:
            low = middle + 1
    if best is None or high != low:
        best = errors_with_fp32_prefix(low)
    return low, best


class _Evaluator:
    """Runs a candidate graph on the reference feeds and compares it with the fp32 graph."""

    def __init__(self, fp32: onnx.ModelProto, feeds: list[dict], threads: int):
        self.feeds, self.threads = feeds, threads
        self.expected = self._run(fp32, len(feeds))

    def __call__(self, model: onnx.ModelProto, samples: int | None = None) -> dict:
        samples = len(self.feeds) if samples is None else samples
        return driving_errors(self.expected[:samples], self._run(model, samples))

    def _run(self, model: onnx.ModelProto, samples: int) -> list[dict[str, np.ndarray]]:
        session = session_from_model(model, self.threads)
        names = [o.name for o in session.get_outputs()]
        return [dict(zip(names, session.run(names, feed))) for feed in self.feeds[:samples]]


class _Feeds:
    """onnxruntime's CalibrationDataReader protocol over a list of feeds."""

    def __init__(self, feeds: list[dict]):
        self._feeds = iter(feeds)

    def get_next(self):
        return next(self._feeds, None)


def _save_atomically(model: onnx.ModelProto, path: Path) -> None:
    if model.ByteSize() >= 2**31:
        raise ExportError(f"{path}: the int8 driving graph is over protobuf's 2 GB limit ({model.ByteSize()} bytes)")
    tmp = path.with_name(path.name + ".tmp")
    onnx.save(model, tmp)
    os.replace(tmp, path)


# --- graph editing: the all-int8 graph's node units, put into the fp32 graph one by one ------------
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
    model.CopyFrom(fp32)  # a memory copy, ~0.1 s for rtvla-small's 140 MB; the caller's graph stays intact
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


def _renamed(node: onnx.NodeProto, names: dict[str, str]) -> onnx.NodeProto:
    """A copy of `node` with the tensors in `names` (inputs or outputs) renamed."""
    copy = onnx.NodeProto()
    copy.CopyFrom(node)
    for field in (copy.input, copy.output):
        for i, tensor in enumerate(field):
            field[i] = names.get(tensor, tensor)
    return copy


# --- measuring: task-level errors against the fp32 graph ------------------------------------------
def driving_errors(expected: list[dict[str, np.ndarray]], found: list[dict[str, np.ndarray]]) -> dict:
    """Waypoint errors in metres (Euclidean, per waypoint: max and p99 over all waypoints of all
    frames) and the visual tokens' cosine to fp32 (per token: min and mean)."""
    errors = {}
    for name in ("path", "speed_waypoints"):
        distance = np.concatenate([np.hypot(*np.moveaxis(f[name] - e[name], -1, 0)).ravel()
                                   for e, f in zip(expected, found)])
        errors[f"{name}_max_m"] = float(distance.max())
        errors[f"{name}_p99_m"] = float(np.percentile(distance, 99))
    a = np.concatenate([e["visual_tokens"].reshape(-1, e["visual_tokens"].shape[-1]) for e in expected])
    b = np.concatenate([f["visual_tokens"].reshape(-1, f["visual_tokens"].shape[-1]) for f in found])
    cosine = (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-30)
    errors["visual_tokens_cosine_min"] = float(cosine.min())
    errors["visual_tokens_cosine_mean"] = float(cosine.mean())
    return errors


def session_from_model(model: onnx.ModelProto, threads: int):
    """A CPU session on an in-memory graph; idle threads do not spin (sessions here run in turns)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


# --- the CPU: which int8 kernels onnxruntime can use here ------------------------------------------
def cpu_int8_support(flags: set[str] | None = None) -> dict:
    """The x86 features onnxruntime's int8 (U8S8) and bf16 kernels dispatch on, from /proc/cpuinfo.

    amx: AMX-INT8 tiles (Sapphire Rapids and later), the fastest int8 path; vnni: AVX-512 VNNI or
    AVX-VNNI 8-bit dot products; avx2: no 8-bit dot product, MLAS multiplies u8 x s8 through 16-bit
    pmaddubsw (int8 there is a smaller gain, not measured by this project); none: no int8 path.
    """
    if flags is None:
        flags = _cpu_flags()
    support = {name: name in flags for name in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8", "amx_bf16")}
    if support["amx_int8"]:
        path = "amx"
    elif support["avx512_vnni"] or support["avx_vnni"]:
        path = "vnni"
    elif support["avx2"]:
        path = "avx2"
    else:
        path = "none"
    support["int8_fast_path"] = path
    return support


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()
