"""The measured modes: one callable per mode, built on the runtime's own runners (what a car runs).

    student vision-only      DrivingRunner.step(frame, speed, target points)
    student vision+language  step(keep_visual_tokens) + LanguageRunner.generate(N tokens, no stop ids)
    teacher vision-only      Preprocessor + TeacherRunner.driving
    teacher KV-cached V+L    Preprocessor + TeacherRunner.explain(N tokens, use_cache=True, no stop ids)
    teacher as shipped V+L   Preprocessor + TeacherRunner.explain(N tokens, use_cache=False, no stop ids)

Stop ids are disabled so that every run decodes exactly N tokens: an untrained model stops at a
random step, and a mean over runs of different lengths would measure nothing. Each callable
returns the times of its parts (prefill, every decode step) for `timing.measure` to keep.
Every mode feeds the same seeded synthetic scene at the camera's native size, so preprocessing is
inside the student's and the teacher's frame time alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import Bundle, open_bundle
from rtvla_edge.runtime.preprocess import Preprocessor
from rtvla_edge.runtime.session import SessionConfig, SessionStatus
from rtvla_edge.runtime.targets import Target


@dataclass(frozen=True)
class Scene:
    frame: np.ndarray  # (H, W, 3) uint8 BGR at the camera's size
    speed: float  # m/s
    target_points: np.ndarray  # (2, 2) m, ego frame


def scene_for(bundle: Bundle, seed: int = 0) -> Scene:
    camera = bundle.manifest["camera"]
    speed, target_points = ego_state(seed)
    return Scene(synthetic_frame(seed, width=camera["width"], height=camera["height"]), float(speed[0]), target_points)


class StudentModes:
    def __init__(self, bundle_dir: str | Path, target: Target, threads: int | None, profile_prefix: str = ""):
        tracing = {"enable_profiling": True, "profile_prefix": profile_prefix + "-driving"} if profile_prefix else {}
        # DrivingRunner sets providers and threads from its own arguments, the rest of the target
        # comes in session_config. Its own warm-up is off: `timing.measure` warms up on the real scene.
        self.driving = DrivingRunner(bundle_dir, providers=target.providers, threads=threads, warmup=0,
                                     session_config=SessionConfig(spin=target.spin, provider_options=target.provider_options,
                                                                  graph_providers=target.graph_providers,
                                                                  **tracing))
        self.bundle = self.driving.bundle
        language_tracing = {"enable_profiling": True, "profile_prefix": profile_prefix + "-language"} if profile_prefix else {}
        self.language = LanguageRunner(self.bundle, target.session_config(threads, **language_tracing))
        self.scene = scene_for(self.bundle)

    @property
    def status(self) -> tuple[SessionStatus, ...]:
        return (self.driving.status, *self.language.status)

    def sessions(self) -> dict:
        return {"driving": self.driving.session, "resampler": self.language.resampler, "decoder": self.language.decoder}

    def vision(self):
        s = self.scene

        def run():
            plan = self.driving.step(s.frame, s.speed, s.target_points)
            return {"inference_ms": plan.inference_ms}

        return run

    def vision_language(self, tokens: int):
        s = self.scene

        def run():
            plan = self.driving.step(s.frame, s.speed, s.target_points, keep_visual_tokens=True)
            commentary = self.language.generate(plan.visual_tokens[None], max_new_tokens=tokens, stop_ids=())
            return {"driving_ms": plan.latency_ms, "prefill_ms": commentary.prefill_ms, "token_ms": commentary.token_ms}

        return run


class TeacherModes:
    def __init__(self, bundle_dir: str | Path, target: Target, threads: int | None, profile_prefix: str = ""):
        from rtvla_edge.runtime.teacher import TeacherRunner

        self.bundle = open_bundle(bundle_dir)
        tracing = {"enable_profiling": True, "profile_prefix": profile_prefix} if profile_prefix else {}
        self.runner = TeacherRunner(self.bundle, target.session_config(threads, **tracing))
        self.preprocess = Preprocessor(self.bundle.config["preprocess"])
        scene = scene_for(self.bundle)
        self.frame = scene.frame
        self.speed = np.array([[scene.speed]], np.float32)
        self.target_points = scene.target_points[None].astype(np.float32)

        self.status: tuple[SessionStatus, ...] = self.runner.status

    def close(self) -> None:
        """Release the sessions (the true-size teacher's ~4 GB) once its modes are measured; the
        bundle and what ran each graph (`status`) stay for the report."""
        self.runner = None

    def sessions(self) -> dict:
        return {"prefix": self.runner.prefix_session, "decoder": self.runner.kv.session, "waypoint_heads": self.runner.heads}

    def warm_up(self) -> None:
        """Prefix, a prefill, one cached decode step, the waypoint pass: every graph at every kind of
        shape the three modes use, for the price of about one vision-only frame."""
        self.runner.explain(self.preprocess(self.frame), self.speed, self.target_points, max_new_tokens=2,
                            use_cache=True, stop_ids=())

    def vision(self):
        def run():
            driving = self.runner.driving(self.preprocess(self.frame), self.speed, self.target_points)
            return {"prefix_ms": driving.prefix_ms, "decoder_ms": driving.decoder_ms}

        return run

    def vision_language(self, tokens: int, use_cache: bool):
        def run():
            e = self.runner.explain(self.preprocess(self.frame), self.speed, self.target_points, max_new_tokens=tokens,
                                    use_cache=use_cache, stop_ids=())
            return {"prefix_ms": e.prefix_ms, "prefill_ms": e.prefill_ms, "token_ms": e.token_ms,
                    "waypoints_ms": e.waypoints_ms}

        return run

    # The frame in two parts, for a profile that times the prefix once for all three modes: the
    # same graph on the same frame in each, and InternViT is most of a vision-only frame.
    def prefix(self):
        """Preprocessing and the prefix graph; keeps the outputs for the `after_prefix` callables."""
        def run():
            self.prefix_outputs = self.runner.prefix(self.preprocess(self.frame), self.speed, self.target_points)

        return run

    def vision_after_prefix(self):
        def run():
            driving = self.runner.driving_from_prefix(self.prefix_outputs)
            return {"decoder_ms": driving.decoder_ms}

        return run

    def vision_language_after_prefix(self, tokens: int, use_cache: bool):
        def run():
            e = self.runner.explain_from_prefix(self.prefix_outputs, max_new_tokens=tokens, use_cache=use_cache,
                                                stop_ids=())
            return {"prefill_ms": e.prefill_ms, "token_ms": e.token_ms, "waypoints_ms": e.waypoints_ms}

        return run
