"""int8 static QDQ of the driving graph, with the layers kept fp32 chosen by a sensitivity sweep.

    driving.onnx (fp32)
      --prepare (RoPE and RMSNorm respelled for onnxruntime's fused kernels, constants folded)--> prepared
      --quantize_static: MinMax ranges on the calibration feeds, QDQ, activations uint8, weights
        int8 per output channel, MatMul/Gemm outputs left fp32 (see below)--> every node int8
      --all int8 within the budget? then done; otherwise
      --sweep: for each quantized node, the prepared graph with ONLY that node int8, run on the
        first reference feeds: the largest share of its bound any budget metric reaches (path and
        speed waypoints in metres, visual-token cosine; the driving gate's metrics) is its sensitivity
      --keep: nodes back to fp32, most sensitive first, until the whole graph stays within
        BUDGET_SHARE of every bound on the reference feeds (the gate measures others)--> out_model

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
from rtvla_edge.quantize.qdq_units import QUANTIZED_OP_TYPES, fuse_bias_into_integer_matmul, quantized_nodes, quantized_only
from rtvla_edge.quantize.rewrites import reciprocal_sqrt_as_div, unpack_split_matmuls
from rtvla_edge.runtime.cpu import cpu_int8_support, saturates_8bit_weights

DEFAULT_MAX_PATH_ERROR_M = 0.05
# The pass meets this share of each bound on its reference frames (calibration frames); the gate
# then measures held-out frames (parity's seeds). rtvla-small with 7-bit weights on the AVX2 EPYC:
# speed waypoints p99 0.149 m here and 0.1501 m at the gate, of a 0.15 bound. 0.9 leaves ten
# times that gap.
BUDGET_SHARE = 0.9
SWEEP_SAMPLES = 2


def quantize_driving_int8(fp32_model: Path, out_model: Path, calibration: Iterable[dict[str, np.ndarray]], *,
                          reference_feeds: list[dict], max_path_error_m: float | None = None,
                          limits: dict | None = None, threads: int = 2, sweep_samples: int = SWEEP_SAMPLES,
                          reduce_range: bool | None = None) -> dict:
    """Quantize `fp32_model` to `out_model` (written atomically) and return the recipe.

    The budget the graph must meet on the reference feeds: `limits`, the driving gate's bounds
    (any of BUDGET_METRICS, as the profile's [gates.int8] names them), with `max_path_error_m` as
    path_max_m on top; neither given: path_max_m = DEFAULT_MAX_PATH_ERROR_M.
    reduce_range: 7-bit weights (-64..63). None: chosen for the CPU this runs on, True where its
    int8 kernels saturate 8-bit weights (`runtime.cpu`: AVX2 without VNNI). The runtime refuses an
    8-bit-weight graph on such a CPU (`runtime.cpu.check_int8_weights_fit`); 7-bit graphs run
    exactly everywhere.
    """
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    fp32_model, out_model = Path(fp32_model), Path(out_model)
    budget = driving_budget(limits, max_path_error_m)
    if not reference_feeds:
        raise InputError("reference_feeds: expected at least one feed to measure the int8 graph on, found none")
    calibration = list(calibration)
    if not calibration:
        raise InputError("calibration: expected at least one feed, found none")
    cpu = cpu_int8_support()
    if reduce_range is None:
        reduce_range = saturates_8bit_weights(cpu)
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
            reduce_range=reduce_range,
            op_types_to_quantize=list(QUANTIZED_OP_TYPES), calibrate_method=CalibrationMethod.MinMax,
            calibration_providers=["CPUExecutionProvider"],
            nodes_to_exclude=activation_products(onnx.load(prepared_path)),
            extra_options={"OpTypesToExcludeOutputQuantization": list(QUANTIZED_OP_TYPES)},
        )
        prepared, all_int8 = onnx.load(prepared_path), onnx.load(all_int8_path)
        candidates = quantized_nodes(all_int8)
        evaluate = _Evaluator(onnx.load(fp32_model), reference_feeds, threads)  # against the graph as exported

        def int8_nodes(names) -> onnx.ModelProto:
            return quantized_only(prepared, all_int8, set(names))

        sweep_feeds = min(sweep_samples, len(reference_feeds))
        all_int8_errors = evaluate(int8_nodes(candidates))
        if within_budget(all_int8_errors, budget):
            # Nothing needs keeping: the sweep (one graph per node, ~90 for rtvla-small) would only rank
            # nodes none of which stays fp32, so it is skipped and the recipe says so.
            sensitivity, ranking, kept = None, list(candidates), 0
        else:
            sensitivity = {name: evaluate(int8_nodes([name]), sweep_feeds) for name in candidates}
            ranking = sorted(candidates, key=lambda name: -over_budget(sensitivity[name], budget))
            kept = _smallest_fp32_prefix(len(ranking), lambda k: within_budget(evaluate(int8_nodes(ranking[k:])), budget))
        final = int8_nodes(ranking[kept:])
        biases_fused = fuse_bias_into_integer_matmul(final)
        errors = evaluate(final)  # what the written file computes
        _save_atomically(final, out_model)
        seconds = time.perf_counter() - started

    op_types = {node.name: node.op_type for node in prepared.graph.node}
    shapes = {t.name: list(t.dims) for t in prepared.graph.initializer}
    weight_shape = {node.name: shapes.get(node.input[1]) for node in prepared.graph.node if len(node.input) > 1}
    kept_nodes = ranking[:kept]
    return {
        "precision": "int8",
        "format": "QDQ (onnxruntime fuses it into MatMulIntegerToFloat / QGemm); MatMul + bias as MatMulIntegerToFloat",
        "activations": "uint8 (asymmetric, per tensor)",
        "weights": f"int8 (symmetric, per output channel{', 7-bit range' if reduce_range else ''})",
        "reduce_range": reduce_range,
        "per_channel": True,
        "op_types": sorted({op_types[name] for name in ranking[kept:]}),
        "outputs_quantized": False,
        "bias_fused_matmuls": biases_fused,
        "not_quantized": "activation x activation MatMuls (attention): no U8S8 kernel, see module docstring",
        "calibration_method": "MinMax",
        "calibration_samples": len(calibration),
        "prepared_with": prepared_with,
        "nodes_int8": len(ranking) - kept,
        "kept_fp32": [{
            "node": name, "op_type": op_types[name], "weight_shape": weight_shape[name],
            "why": (f"alone at int8 it uses {over_budget(sensitivity[name], budget):.0%} of the budget "
                    f"({worst_metric(sensitivity[name], budget)}; max over {sweep_feeds} reference frames); "
                    f"keeping the {kept} most sensitive nodes fp32 is the smallest such set that keeps the graph "
                    f"within {BUDGET_SHARE:.0%} of it"),
            "budget_share": over_budget(sensitivity[name], budget),
            "path_error_m": sensitivity[name]["path_max_m"],
        } for name in kept_nodes],
        "sensitivity": {"measure": "the largest share of its bound any budget metric reaches with only this "
                                   "node int8, others fp32 (1 = at the bound)",
                        "reference_samples": sweep_feeds,
                        "nodes": {name: round(over_budget(sensitivity[name], budget), 6) for name in ranking}}
        if sensitivity is not None else {
            "skipped": f"every node int8 uses {over_budget(all_int8_errors, budget):.0%} of the budget "
                       f"({worst_metric(all_int8_errors, budget)}; max over {len(reference_feeds)} reference "
                       f"frames; the pass allows {BUDGET_SHARE:.0%}): no node needs keeping fp32, so no node "
                       f"was swept"},
        "budget": budget,
        "max_path_error_m": budget.get("path_max_m"),
        "errors": errors,
        "all_int8_errors": all_int8_errors,  # every node int8, before any is kept: what the sweep started from
        "reference_samples": len(reference_feeds),
        "cpu": cpu,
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
    4. A MatMul whose product is only split apart (EVA-02's packed SwiGLU fc1) becomes one MatMul per
       part (`rewrites.unpack_split_matmuls`): the same int8 weights, no Split pass.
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
    unpacked = unpack_split_matmuls(model)
    onnx.save(model, dst)
    return {"patch_rope_fused": rope, "rms_norms_respelled": norms, "split_matmuls_unpacked": unpacked,
            "onnxruntime_level": "basic (constant folding, redundant-node elimination)"}


def activation_products(model: onnx.ModelProto) -> list[str]:
    """MatMuls whose both operands are computed (attention), which stay fp32 (see module docstring).

    (The quantizer's own MatMulConstBOnly option is honoured by its QOperator mode only.)
    """
    constants = {t.name for t in model.graph.initializer}
    return [n.name for n in model.graph.node if n.op_type == "MatMul" and n.input[1] not in constants]


# The driving gate's metrics (quantize/gates.METRICS, as profiles name them) -> driving_errors' keys.
BUDGET_METRICS = {"path_max_m": "path_max_m", "path_p99_m": "path_p99_m", "speed_max_m": "speed_waypoints_max_m",
                  "speed_p99_m": "speed_waypoints_p99_m", "visual_cosine_min": "visual_tokens_cosine_min"}


def driving_budget(limits: dict | None, max_path_error_m: float | None) -> dict[str, float]:
    """The bounds the int8 graph must meet: the gate's driving limits, max_path_error_m as path_max_m.

    Why all of them and not the path alone: the gate holds the bundle to each, so a pass that
    watched only the path could hand over a graph the gate then refuses (rtvla-small with 7-bit
    weights on the AVX2 EPYC failed its int8 gate on speed waypoints alone: p99 0.1501 m of 0.15)."""
    budget = {name: float(value) for name, value in (limits or {}).items() if name in BUDGET_METRICS}
    if max_path_error_m is not None:
        budget["path_max_m"] = float(max_path_error_m)
    if not budget:
        budget["path_max_m"] = DEFAULT_MAX_PATH_ERROR_M
    for name, value in budget.items():
        cosine = name == "visual_cosine_min"
        if not (0 < value < 1 if cosine else value > 0):
            given = max_path_error_m if name == "path_max_m" and max_path_error_m is not None else value
            what = "a cosine between 0 and 1" if cosine else "a positive number of metres"
            raise InputError(f"{'max_path_error_m' if name == 'path_max_m' else name}: expected {what}, found {given!r}")
    return budget


def _shares(errors: dict, budget: dict) -> dict[str, float]:
    """Each budget metric's share of its bound (1 = at it): metres over metres, a cosine's distance
    from 1 over the bound's."""
    return {name: ((1 - errors[BUDGET_METRICS[name]]) / (1 - bound) if name == "visual_cosine_min"
                   else errors[BUDGET_METRICS[name]] / bound) for name, bound in budget.items()}


def over_budget(errors: dict, budget: dict) -> float:
    """The largest share of its bound any budget metric reaches (1 = at the bound)."""
    return max(_shares(errors, budget).values())


def within_budget(errors: dict, budget: dict) -> bool:
    return over_budget(errors, budget) <= BUDGET_SHARE


def worst_metric(errors: dict, budget: dict) -> str:
    shares = _shares(errors, budget)
    name = max(shares, key=shares.get)
    return f"{name} {errors[BUDGET_METRICS[name]]:.4g} of {budget[name]:g}"


def _smallest_fp32_prefix(candidates: int, meets_budget_with_fp32_prefix) -> int:
    """Smallest k >= 1 such that keeping the k most sensitive nodes fp32 meets the budget, by binary
    search (errors shrink as more nodes stay fp32), given that k = 0 (all int8) is known to fail;
    k = candidates is all fp32 and always passes."""
    low, high = 1, candidates  # invariant: prefix low - 1 fails, prefix high passes
    while low < high:
        middle = (low + high) // 2
        if meets_budget_with_fp32_prefix(middle):
            high = middle
        else:
            low = middle + 1
    return low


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
    # The scale errors are read against: the farthest fp32 path waypoint (a random init plans
    # paths well under a metre; a trained model's reach tens of metres).
    errors["path_extent_m"] = float(max(np.hypot(*np.moveaxis(e["path"], -1, 0)).max() for e in expected))
    errors["visual_tokens_cosine_min"] = float(cosine.min())
    errors["visual_tokens_cosine_mean"] = float(cosine.mean())
    return errors


def session_from_model(model: onnx.ModelProto, threads: int, *, flush_denormals: bool = False):
    """A CPU session on an in-memory graph; idle threads do not spin (sessions here run in turns).

    flush_denormals: onnxruntime's session.set_denormal_as_zero (FTZ/DAZ on its threads). The
    driving LM's causal mask makes half of each softmax row exp(-3.4e38 - max), which MLAS's exp
    returns as a denormal; summing and multiplying denormals is slow on x86 (measured on one
    (1, 8, 553, 553) masked Softmax here: 7.9 ms, 3.1 ms with this flag, identical output).
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if flush_denormals:
        options.add_session_config_entry("session.set_denormal_as_zero", "1")
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
