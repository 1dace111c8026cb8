"""Where the int8 driving search runs its candidate graphs: on every backend the bundle is gated on.

The search keeps nodes fp32 until the whole graph meets the gate's budget (quantize/driving.py).
That budget is only met where it was measured: OpenVINO executes the same QDQ graph with its own
kernels and, at its bf16 hint, runs what the graph leaves in float in bf16, so a node set chosen on
onnxruntime can miss the gate there (rtvla-small's, searched on onnxruntime, passed its int8 gates
on onnxruntime and failed path_p99_rel on openvino-bf16 by 0.0005 on this project's AVX-512 EPYC),
and one chosen on OpenVINO alone can miss it on onnxruntime (speed_p99_rel 0.0311 of 0.03 there).
A bundle for an OpenVINO target is gated on both, so its search measures each candidate on both
and holds the worse figure of each metric to the budget.

    for_target(target) -> backends     onnxruntime's CPU provider (every bundle's own gates run
                                       there), and OpenVINO at the target's options where the
                                       target needs its own gates; candidates compile uncached
    worst(errors)                      the worse of each metric over the backends' figures
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import onnx

from rtvla_edge.runtime.gated_targets import execution_key
from rtvla_edge.runtime.openvino_backend import open_openvino, precision_hint
from rtvla_edge.runtime.targets import gates_per_target


@dataclass(frozen=True)
class CandidateBackend:
    label: str  # what the recipe records as `measured_on`: "onnxruntime CPU" | "openvino/<hint>"
    open: Callable[[Path, int], object]  # (graph file, threads) -> a session: get_outputs(), run(names, feed)


def cpu_session(graph: onnx.ModelProto | Path, threads: int, *, flush_denormals: bool = False):
    """A CPU session on an in-memory graph or a graph file; idle threads do not spin (sessions here
    run in turns).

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
    source = str(graph) if isinstance(graph, Path) else graph.SerializeToString()
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])


ONNXRUNTIME_CPU = CandidateBackend("onnxruntime CPU", lambda path, threads: cpu_session(path, threads))


def openvino_candidates(provider_options: dict) -> CandidateBackend:
    """Candidates compiled by OpenVINO at a target's options ({"openvino": {...}})."""
    options = dict(provider_options.get("openvino", {}))

    def open_candidate(path: Path, threads: int):
        # Not cached: every candidate is compiled once (the search rewrites one file), and its blob
        # would only fill the user's cache.
        return open_openvino(path, None, options, threads, flush_denormals=True)

    return CandidateBackend(execution_key(precision_hint(provider_options)), open_candidate)


def for_target(target) -> tuple[CandidateBackend, ...]:
    """The backends a bundle for `target` (runtime.targets.Target) is gated on, so searched on."""
    if not gates_per_target(target):
        return (ONNXRUNTIME_CPU,)
    return openvino_candidates(target.provider_options), ONNXRUNTIME_CPU


def label(backends: tuple[CandidateBackend, ...]) -> str:
    """What the recipe records as `measured_on`: "onnxruntime CPU", "openvino/bf16 + onnxruntime CPU"."""
    return " + ".join(backend.label for backend in backends)


def worst(errors: list[dict]) -> dict:
    """Per metric, the worst of several backends' driving figures: the lowest cosine, else the largest."""
    return {name: (min if "cosine" in name else max)(e[name] for e in errors) for name in errors[0]}
