"""The embedded runtime: what a vehicle image carries.

Imports numpy, opencv, onnxruntime and the standard library only (`tokenizers`, `cryptography` and
`openvino` on use, for text, signatures and the OpenVINO backend), never torch or onnx, and nothing from rtvla_edge but `core` and
this package (pyproject.toml's import contracts; tests/runtime/test_torch_free.py).

    manifest, schema, binding, onnx_wire, signature   open and verify a bundle
    session, cpu, denormals, targets                   onnxruntime sessions, providers, CPU facts
    openvino_backend                                   OpenVINO sessions behind the same interface
    gated_targets                                      which targets a bundle was gated on; why OpenVINO may not run it
    preprocess, checks, driving                        the driving runner
    kv_decoder, language, teacher                      KV-cached greedy decoding (student, teacher)
    vocabulary, tokenizer                              a bundle's pruned vocabulary, tokenizer identity
    controller, carla_agent, carla_sensors             waypoints -> controls, the CARLA agent
    recorder, log_reader, overlay                      the bounded recorder, its dumps, drawing plans
"""

from rtvla_edge.runtime.controller import Control, WaypointController
from rtvla_edge.runtime.driving import DrivingRunner, Plan, RunnerStats
from rtvla_edge.runtime.language import Commentary, LanguageRunner
from rtvla_edge.runtime.log_reader import load_log
from rtvla_edge.runtime.manifest import Bundle, open_bundle
from rtvla_edge.runtime.recorder import Recorder
from rtvla_edge.runtime.session import SessionConfig, SessionStatus

__all__ = [
    "Control", "WaypointController", "Recorder", "load_log",
    "DrivingRunner", "Plan", "RunnerStats", "LanguageRunner", "Commentary",
    "Bundle", "open_bundle", "SessionConfig", "SessionStatus",
]
