"""int8 static QDQ of the driving graph, with the layers kept fp32 chosen by a measured sensitivity search.

    driving.onnx (fp32)
      --prepare (RoPE and RMSNorm respelled for onnxruntime's fused kernels, constants folded)--> prepared
      --quantize_static: MinMax ranges on the calibration feeds, QDQ, activations uint8, weights
        int8 per output channel, MatMul/Gemm outputs left fp32 (see below)--> every node int8
      --all int8 within the budget? then done; otherwise
      --sensitivity: the prepared graph with ONLY some nodes int8, run on the first reference feeds
        on the backends the bundle is gated on (quantize/candidates.py; the worse figure of each
        metric): the largest share of its bound any budget metric gains over the same graph with
        no node int8 there (path and speed waypoints in metres, visual-token cosine; the driving
        gate's metrics) is their sensitivity; measured for groups of nodes, split best-first down
        to the nodes that rank first (quantize/sensitivity.py)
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

Why measured and not a name list: which layers a random-init or a trained model cannot quantize is
a property of its weights and activations, not of their names. Each figure is measured with all
nodes outside it fp32, so figures do not mask each other; keeping nodes back stops at the smallest
prefix of the ranking that meets the budget (checked on the whole graph, since errors add up).
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import onnx

from rtvla_edge.core.errors import ExportError, InputError
from rtvla_edge.core.profiles import METRICS
from rtvla_edge.quantize.candidates import ONNXRUNTIME_CPU, CandidateBackend, label, worst
from rtvla_edge.quantize.qdq_units import QUANTIZED_OP_TYPES, fuse_bias_into_integer_matmul, quantized_nodes, quantized_only
from rtvla_edge.quantize.rewrites import reciprocal_sqrt_as_div, unpack_split_matmuls
from rtvla_edge.quantize.sensitivity import GROUP_SIZE, search_fp32_keep
from rtvla_edge.runtime.cpu import cpu_int8_support, saturates_8bit_weights
from rtvla_edge.validate.gates import driving_figures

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
                          reduce_range: bool | None = None, group_size: int = GROUP_SIZE,
                          candidates: tuple[CandidateBackend, ...] = (ONNXRUNTIME_CPU,)) -> dict:
    """Quantize `fp32_model` to `out_model` (written atomically) and return the recipe.

    The budget the graph must meet on the reference feeds: `limits`, the driving gate's bounds
    (any of BUDGET_METRICS, as the profile's [gates.int8] names them), with `max_path_error_m` as
    path_max_m on top; neither given: path_max_m = DEFAULT_MAX_PATH_ERROR_M.
    reduce_range: 7-bit weights (-64..63). None: chosen for the CPU this runs on, True where its
    int8 kernels saturate 8-bit weights (`runtime.cpu`: AVX2 without VNNI). The runtime refuses an
    8-bit-weight graph on such a CPU (`runtime.cpu.check_int8_weights_fit`); 7-bit graphs run
    exactly everywhere.
    group_size: the sensitivity search's first groups (quantize/sensitivity.py; 1 = every node alone).
    candidates: the backends the search runs its candidates on, those the bundle is gated on
    (quantize/candidates.for_target), the worse figure of each held to the budget; the reference
    stays the fp32 graph on onnxruntime.
    """
    import onnxruntime as ort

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
        prepared_with = prepare_fp32(fp32_model, tmp / "prepared.onnx")
        quantize_every_node(tmp / "prepared.onnx", tmp / "all_int8.onnx", calibration, reduce_range)
        prepared = _weights_apart(tmp / "prepared.onnx", "prepared.weights")
        all_int8 = _weights_apart(tmp / "all_int8.onnx", "all_int8.weights")
        evaluate = _Evaluator(fp32_model, reference_feeds, threads, tmp / "candidate.onnx",  # against the graph as exported
                              candidates)
        choice = _choose_int8_nodes(prepared, all_int8, evaluate, budget, min(sweep_samples, len(reference_feeds)),
                                    group_size)
        final = quantized_only(prepared, all_int8, set(choice.int8_names))
        biases_fused = fuse_bias_into_integer_matmul(final)
        errors = evaluate(final)  # what the written file computes
        onnx.load_external_data_for_model(final, str(tmp))  # the written graph holds its weights
        _save_atomically(final, out_model)
        seconds = time.perf_counter() - started
    return {
        "precision": "int8",
        "format": "QDQ (onnxruntime fuses it into MatMulIntegerToFloat / QGemm); MatMul + bias as MatMulIntegerToFloat",
        "activations": "uint8 (asymmetric, per tensor)",
        "weights": f"int8 (symmetric, per output channel{', 7-bit range' if reduce_range else ''})",
        "reduce_range": reduce_range,
        "per_channel": True,
        "op_types": sorted({node.op_type for node in prepared.graph.node if node.name in set(choice.int8_names)}),
        "outputs_quantized": False,
        "bias_fused_matmuls": biases_fused,
        "not_quantized": "activation x activation MatMuls (attention): no U8S8 kernel, see module docstring",
        "calibration_method": "MinMax",
        "calibration_samples": len(calibration),
        "prepared_with": prepared_with,
        "nodes_int8": len(choice.int8_names),
        **choice.recipe(prepared, budget, group_size, len(reference_feeds)),
        "budget": budget,
        "max_path_error_m": budget.get("path_max_m"),
        "errors": errors,
        "all_int8_errors": choice.all_int8_errors,  # every node int8, before any is kept: what the search started from
        "reference_samples": len(reference_feeds),
        "measured_on": label(candidates),
        "cpu": cpu,
        "onnxruntime": ort.__version__,
        "seconds": round(seconds, 1),
    }


def quantize_every_node(prepared: Path, out: Path, calibration: list[dict], reduce_range: bool) -> None:
    """Every eligible node of the prepared graph as QDQ int8 (U8 activations, S8 per-channel weights,
    MinMax on the calibration feeds), attention's activation products and MatMul outputs left fp32."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    with preprocessing_advice_dropped():
        quantize_static(
            str(prepared), str(out), _Feeds(calibration), quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
            reduce_range=reduce_range,
            op_types_to_quantize=list(QUANTIZED_OP_TYPES), calibrate_method=CalibrationMethod.MinMax,
            calibration_providers=["CPUExecutionProvider"],
            nodes_to_exclude=activation_products(onnx.load(prepared)),
            extra_options={"OpTypesToExcludeOutputQuantization": list(QUANTIZED_OP_TYPES)},
        )


class _PreprocessingAdvice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Please consider") or "pre-processing" not in str(record.msg)


@contextlib.contextmanager
def preprocessing_advice_dropped():
    """onnxruntime's `quantize_static` logs, on the root logger, twice per call, "Please consider to run
    pre-processing before quantization" with a URL, whenever its input lacks the tag its own
    `quant_pre_process` writes. A user cannot act on it: `prepare_fp32` is this graph's
    pre-processing (onnxruntime's basic optimizations and constant folding, plus the rewrites it
    lists), and the tag would claim a tool that did not run. So those two records are dropped, and
    only while the quantizer runs; every other record of the quantizer still reaches the handlers."""
    root, advice = logging.getLogger(), _PreprocessingAdvice()
    root.addFilter(advice)
    try:
        yield
    finally:
        root.removeFilter(advice)


@dataclass
class _Int8Choice:
    """Which nodes run int8: all of them, or all but the search's shortest sensitive prefix."""

    int8_names: list[str]
    kept_nodes: list[str]
    all_int8_errors: dict
    search: object | None  # sensitivity.KeepSearch, or None when every node int8 met the budget
    errors_alone: dict  # a ranked node's errors with only it int8
    sweep_feeds: int
    floor_share: float  # the largest budget share with no node int8 (the backend's own rounding)

    def recipe(self, prepared: onnx.ModelProto, budget: dict, group_size: int, reference_samples: int) -> dict:
        """The recipe's `kept_fp32` (each node and why) and `sensitivity` (the search, or why none ran)."""
        search, alone = self.search, self.errors_alone
        if search is None:
            return {"kept_fp32": [], "sensitivity": {
                "skipped": f"every node int8 uses {over_budget(self.all_int8_errors, budget):.0%} of the budget "
                           f"({worst_metric(self.all_int8_errors, budget)}; max over {reference_samples} reference "
                           f"frames; the pass allows {BUDGET_SHARE:.0%}): no node needs keeping fp32, so no node "
                           f"was swept"}}
        op_types = {node.name: node.op_type for node in prepared.graph.node}
        shapes = {t.name: list(t.dims) for t in prepared.graph.initializer}
        weight_shape = {node.name: shapes.get(node.input[1]) for node in prepared.graph.node if len(node.input) > 1}
        kept = [{
            "node": name, "op_type": op_types[name], "weight_shape": weight_shape[name],
            "why": (f"alone at int8 it adds {search.node_shares[name]:.0%} of the budget to the backend's own "
                    f"{self.floor_share:.0%} ({worst_metric(alone[name], budget)}; max over {self.sweep_feeds} "
                    f"reference frames); "
                    f"keeping the {search.kept} nodes ranked most sensitive fp32 is the shortest prefix of the "
                    f"ranking that keeps the graph within {BUDGET_SHARE:.0%} of it"),
            "budget_share": search.node_shares[name],
            "path_error_m": alone[name]["path_max_m"],
        } for name in self.kept_nodes]
        return {"kept_fp32": kept, "sensitivity": {
            "measure": "the largest share of its bound any budget metric gains with only these nodes int8, "
                       "others fp32, over the same graph with none int8 on the backend searched on (1 = the bound)",
            "floor_share": round(self.floor_share, 6),
            "search": f"groups of {group_size} consecutive nodes, the most sensitive split in halves until a "
                      f"single node is ranked (quantize/sensitivity.py)",
            "reference_samples": self.sweep_feeds,
            "nodes": {name: round(share, 6) for name, share in search.node_shares.items()},  # in ranked order
            "groups": [{"nodes": names, "share": round(share, 6)} for names, share in search.group_shares],
            "evaluations": search.evaluations}}


def _choose_int8_nodes(prepared, all_int8, evaluate, budget: dict, sweep_feeds: int, group_size: int) -> _Int8Choice:
    """Every node int8 when that meets the budget; else the search's shortest prefix of its ranking kept fp32."""
    candidates = quantized_nodes(all_int8)

    def int8_nodes(names) -> onnx.ModelProto:
        return quantized_only(prepared, all_int8, set(names))

    all_int8_errors = evaluate(int8_nodes(candidates))
    errors_alone: dict[str, dict] = {}
    floor: dict[str, float] = {}  # each metric's share with no node int8: the backend's own rounding

    def share_alone(names: list[str]) -> float:
        """What these nodes at int8 add to the backend's floor. On onnxruntime the floor is fp32
        rounding (~1e-5 of the budget); at OpenVINO's bf16 hint it was 29.5% of it on rtvla-small,
        so absolute shares ranked every node alike (23-59%) and the search kept 77 of 97 fp32."""
        if not floor:
            floor.update(_shares(evaluate(int8_nodes([]), sweep_feeds), budget))
        errors = evaluate(int8_nodes(names), sweep_feeds)
        if len(names) == 1:
            errors_alone[names[0]] = errors
        return max(share - floor[name] for name, share in _shares(errors, budget).items())

    def meets_budget(kept_fp32: list[str]) -> bool:
        return within_budget(evaluate(int8_nodes(set(candidates) - set(kept_fp32))), budget)

    # Nothing needs keeping when every node int8 is within budget: the search would only rank
    # nodes none of which stays fp32, so it is skipped and the recipe says so.
    search = None if within_budget(all_int8_errors, budget) else \
        search_fp32_keep(candidates, share_alone, meets_budget, group_size)
    kept_nodes = search.ranking[:search.kept] if search else []
    return _Int8Choice([name for name in candidates if name not in kept_nodes], kept_nodes, all_int8_errors, search,
                       errors_alone, sweep_feeds, max(floor.values(), default=0.0))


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
    Each step is exact up to float rounding; the errors are measured against the original.
    """
    import onnxruntime as ort

    from rtvla_edge.exporters.passes import PASS_RECORDS, fuse_patch_rope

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
    return {"patch_rope_fused": rope, **PASS_RECORDS["fuse_patch_rope"], "rms_norms_respelled": norms,
            "split_matmuls_unpacked": unpacked, "onnxruntime_level": "basic (constant folding, redundant-node elimination)"}


def activation_products(model: onnx.ModelProto) -> list[str]:
    """MatMuls whose both operands are computed (attention), which stay fp32 (see module docstring).

    (The quantizer's own MatMulConstBOnly option is honoured by its QOperator mode only.)
    """
    constants = {t.name for t in model.graph.initializer}
    return [n.name for n in model.graph.node if n.op_type == "MatMul" and n.input[1] not in constants]


# The driving gate's metrics (core.profiles.METRICS): the bounds this pass budgets for, measured as
# the gate measures them (driving_errors).
BUDGET_METRICS = tuple(metric for metric, (graph, _) in METRICS.items() if graph == "driving")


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
    """Each budget metric's share of its bound (1 = at it): an error over its bound, a cosine's distance
    from 1 over the bound's."""
    return {name: ((1 - errors[name]) / (1 - bound) if name == "visual_cosine_min" else errors[name] / bound)
            for name, bound in budget.items()}


def over_budget(errors: dict, budget: dict) -> float:
    """The largest share of its bound any budget metric reaches (1 = at the bound)."""
    return max(_shares(errors, budget).values())


def within_budget(errors: dict, budget: dict) -> bool:
    return over_budget(errors, budget) <= BUDGET_SHARE


def worst_metric(errors: dict, budget: dict) -> str:
    shares = _shares(errors, budget)
    name = max(shares, key=shares.get)
    return f"{name} {errors[name]:.4g} of {budget[name]:g}"


class _Evaluator:
    """Runs a candidate graph on the reference feeds and compares it with the fp32 graph.

    A candidate is written as a graph file beside the weight files its initializers reference
    (`_weights_apart`), and opened from there: building and serializing a 140 MB graph in memory
    for each of the search's ~50 graphs cost 0.6 s of its ~1.4 s on the AVX2 EPYC (rtvla-small), a
    graph of references 0.01 s; the outputs are bit-identical (an ad-hoc probe, session 6).
    """

    def __init__(self, fp32_path: Path, feeds: list[dict], threads: int, candidate_path: Path,
                 candidates: tuple[CandidateBackend, ...]):
        self.feeds, self.threads, self.candidate_path, self.candidates = feeds, threads, candidate_path, candidates
        self.expected = self._run(ONNXRUNTIME_CPU, fp32_path, len(feeds))

    def __call__(self, model: onnx.ModelProto, samples: int | None = None) -> dict:
        samples = len(self.feeds) if samples is None else samples
        onnx.save(model, self.candidate_path)
        return worst([driving_errors(self.expected[:samples], self._run(backend, self.candidate_path, samples))
                      for backend in self.candidates])

    def _run(self, backend: CandidateBackend, path: Path, samples: int) -> list[dict[str, np.ndarray]]:
        session = backend.open(path, self.threads)
        names = [o.name for o in session.get_outputs()]
        return [dict(zip(names, session.run(names, feed))) for feed in self.feeds[:samples]]


def _weights_apart(path: Path, weights_name: str) -> onnx.ModelProto:
    """The graph at `path` rewritten with its weights in the file `weights_name` beside it; -> the
    graph with its initializers as references to that file (their data not loaded)."""
    onnx.save_model(onnx.load(path), path, save_as_external_data=True, all_tensors_to_one_file=True,
                    location=weights_name)
    return onnx.load(path, load_external_data=False)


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
    """The driving gate's figures (validate.gate_runs.driving_figures: waypoint errors per point in
    metres and relative to each sample's extent, max and p99; the visual tokens' cosine) over feeds."""
    def batch(outputs: list[dict]) -> dict:
        return {name: np.concatenate([o[name] for o in outputs]) for name in ("path", "speed_waypoints", "visual_tokens")}

    return driving_figures(batch(expected), batch(found))
