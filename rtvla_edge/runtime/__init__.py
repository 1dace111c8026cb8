"""The embedded runtime: what a vehicle image carries.

Imports numpy, opencv, onnxruntime and the standard library only, never torch, and nothing from
rtvla_edge but `rtvla_edge.errors`, `rtvla_edge.config`, `rtvla_edge.tokens` and this package.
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
