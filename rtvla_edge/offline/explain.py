"""Post-hoc explanation (paper Sec. 4.5): commentary for logged frames, away from the control loop.

    log frame (JPEG, decoded) --DrivingRunner.step--> V^S --LanguageRunner.generate--> tokens (+ text)

The real-time path never runs the language branch: the car records (`runtime.recorder`), and when
an explanation is wanted the driving graph is re-run on each logged frame to recover its visual
tokens V^S, which the resampler and decoder turn into commentary.

Online and offline explanations agree exactly when both start from the same pixels. The log stores
each frame as JPEG, so offline sees the decoded JPEG; the CARLA agent therefore drives on that same
decoded JPEG (`carla_agent.as_recorded`), and `explain_frame` should be given it too. Same pixels,
same graph, same session options -> the same V^S and, greedy decoding being deterministic, the
same tokens. `replay_error_m` checks that claim per frame: the largest difference between the path
re-computed now and the path the log recorded (0.0 when the frame, the bundle and the provider are
those that drove; a few millimetres when the log was recorded from frames the model saw before
JPEG compression or on another provider).

Torch-free: numpy, opencv, onnxruntime and the runtime package only.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Callable

import numpy as np

from rtvla_edge.core.errors import InputError
from rtvla_edge.runtime.driving import DrivingRunner, Plan
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.log_reader import FrameBound, read_frame_image, read_log_index
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.session import SessionConfig


@dataclass(frozen=True)
class Explanation:
    """One frame's commentary and the plan the driving graph made for it."""

    tokens: list[int]  # greedy ids before the first stop token
    text: str | None  # None when the bundle ships no tokenizer
    prefill_ms: float  # resampler + prefill + first token
    token_ms: list[float]  # per decode step after the first token
    plan: Plan


@dataclass(frozen=True)
class LoggedExplanation:
    frame_id: int
    timestamp: float
    speed: float
    target_points: np.ndarray
    explanation: Explanation
    replay_error_m: float | None  # max |re-computed path - logged path|; None if the log has no path

    def to_json(self) -> dict:
        e = self.explanation
        return {
            "frame_id": self.frame_id, "timestamp": self.timestamp, "speed_mps": self.speed,
            "target_points": self.target_points.tolist(), "tokens": e.tokens, "text": e.text,
            "prefill_ms": round(e.prefill_ms, 3),
            "decode_ms_per_token": round(float(np.mean(e.token_ms)), 3) if e.token_ms else None,
            "replay_error_m": self.replay_error_m,
        }


def explain_frame(runner: DrivingRunner, language: LanguageRunner, frame: np.ndarray, speed: float,
                  target_points, *, max_new_tokens: int | None = None) -> Explanation:
    """Commentary for one frame: the driving graph for V^S, then greedy decoding (module docstring)."""
    plan = runner.step(frame, speed, target_points, keep_visual_tokens=True)
    commentary = language.generate(plan.visual_tokens[None], max_new_tokens=max_new_tokens)  # (1, N, D)
    return Explanation(tokens=commentary.sequences()[0], text=commentary.texts[0] if commentary.texts else None,
                       prefill_ms=commentary.prefill_ms, token_ms=list(commentary.token_ms), plan=plan)


def explain_log(log_dir: str | os.PathLike, bundle_dir: str | os.PathLike, *,
                frames: list[tuple[int, int]] | None = None, max_new_tokens: int | None = None,
                providers: tuple[str, ...] = ("cpu",), allow_downgrade: bool = False,
                progress: Callable[[str], None] | None = None, trusted_keys=None) -> list[LoggedExplanation]:
    """Explain the frames of a recorder dump; `frames` are (first, last) frame-id spans (`parse_frames`),
    selected before any other entry is checked in full; with `trusted_keys`, a bundle none of them
    signed is refused (as DrivingRunner does). Each frame's header must fit the bundle's camera
    (`runtime.log_reader.FrameBound`) before it is decoded."""
    if max_new_tokens is not None and (isinstance(max_new_tokens, bool) or not isinstance(max_new_tokens, int)
                                       or max_new_tokens < 1):
        raise InputError(f"max_new_tokens: expected an int >= 1, found {max_new_tokens!r}")
    index = read_log_index(log_dir, frames)  # a bad log fails before the bundle is even opened
    bundle = open_bundle(bundle_dir, trusted_keys)
    bound = FrameBound.of(bundle.manifest["camera"])
    entries = [(frame, read_frame_image(frame, bound)) for frame in index.frames]  # all before any session opens
    # No warm-up: nothing here has a deadline, and warm-up runs would not change any output.
    runner = DrivingRunner(bundle, providers=providers, allow_downgrade=allow_downgrade, warmup=0)
    language = LanguageRunner(runner.bundle, SessionConfig(providers=providers, allow_downgrade=allow_downgrade))
    if max_new_tokens is not None:
        language.max_tokens_for(max_new_tokens)  # within what the decoder holds: refused before any frame runs
    results = []
    for i, (entry, image) in enumerate(entries, start=1):
        explanation = explain_frame(runner, language, image, entry.speed, entry.target_points,
                                    max_new_tokens=max_new_tokens)
        results.append(LoggedExplanation(entry.frame_id, entry.timestamp, entry.speed, entry.target_points,
                                         explanation, replay_error(entry.plan.get("path"), explanation.plan)))
        if progress:
            progress(f"explain: frame {entry.frame_id} ({i}/{len(entries)}): {len(explanation.tokens)} tokens")
    return results


def parse_frames(spec: str) -> list[tuple[int, int]]:
    """"3,5,10-12" -> [(3, 3), (5, 5), (10, 12)]: frame ids as the log records them, spans inclusive."""
    spans = []
    for part in spec.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not match:
            raise InputError(f"--frames {spec!r}: expected frame ids and inclusive ranges like 3,5,10-12, "
                             f"found {part!r}")
        first, last = int(match[1]), int(match[2] or match[1])
        if last < first:
            raise InputError(f"--frames {spec!r}: range {part.strip()!r} ends before it starts")
        spans.append((first, last))
    return spans


def replay_error(logged: object, plan: Plan) -> float | None:
    """max |re-computed path - logged path| in metres; None when the log holds no path of this shape."""
    if not isinstance(logged, np.ndarray) or logged.shape != plan.path.shape:
        return None
    return float(np.abs(plan.path.astype(np.float64) - logged).max())
