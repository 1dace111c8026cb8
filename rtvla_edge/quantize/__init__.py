"""Reduced precision: the ladder fp32 -> fp16 -> int8 -> int4, as graph passes on a verified fp32
bundle, each result proven by task-level gates against the fp32 checkpoint (design.md section 8).

    precision      the ladder as data; which target runs which precision
    language       decoder/resampler weights as MatMulNBits (8/4-bit), LM head, shared embedding table
    driving        the driving graph as static QDQ int8 (calibrated), some nodes kept fp32 by
    sensitivity    a best-first search over groups of nodes for the shortest list to keep fp32
    fp16           fp16 graphs for GPU targets (norms, softmax, residual sums kept fp32)
    rewrites       exact respellings applied before a pass (RMSNorm as onnxruntime fuses it)
    calibration    calibration feeds: seeded synthetic scenes or a folder of frames
    convert        one graph at a precision: the pass that makes it, its manifest entry and metadata
    gates          the task-level metrics, their verdicts and limits (pure); gate_runs: torch vs
                   bundle, and the gates run on a bundle
    judge          the trained-decoder judge (SmolLM2-135M-Instruct): token agreement per precision
    bundle         derive / export / validate a reduced-precision bundle, atomically
    auto           --precision auto: measure every precision here, keep per graph the fastest that passes

Heavy modules (onnx, onnxruntime's quantizer, torch) load on first use of their names, so
`rtvla_edge.profiles` can read gate limits without them.
"""

from __future__ import annotations

import importlib

from rtvla_edge.quantize.gates import GateCheck, GateReport, format_gates, judge
from rtvla_edge.quantize.precision import CHOICES, GRAPH_PRECISION, GRAPHS, PRECISIONS, check_precision, check_target

_LAZY = {
    "quantize_bundle": "bundle", "export_quantized": "bundle", "validate_quantized": "bundle",
    "QuantizeResult": "bundle",
    "quantize_weights": "language", "lm_head_as_matmul": "language",
    "quantize_driving_int8": "driving",
    "convert_fp16": "fp16",
    "calibration_feeds": "calibration", "calibration_source": "calibration",
    "trained_decoder_figures": "judge",
    "choose_auto": "auto",
}

__all__ = ["CHOICES", "GRAPHS", "GRAPH_PRECISION", "PRECISIONS", "GateCheck", "GateReport", "check_precision",
           "check_target", "format_gates", "judge", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"rtvla_edge.quantize.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'rtvla_edge.quantize' has no attribute {name!r}")
