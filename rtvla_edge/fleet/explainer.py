"""The explain worker: a batch of (log, frame) items -> a batch of result rows (torch-free).

`FrameExplainer` is the class both engines run (`engine.py`): on Ray it is the actor class of
`map_batches`, constructed once per actor, so the driving and language sessions open once per
worker, not once per batch. Its onnxruntime sessions use exactly the `threads` CPUs the actor
reserved: onnxruntime's default (every core) under several actors per machine would put N x cores
threads on the cores and slow every worker down. Spinning is off: the driving and the language
sessions hand over to each other every frame, and a pool spinning after its run would hold the
cores the next session needs (the same finding as `session.one_shot`).

One frame failing (an unreadable or changed image, a bad reading, an onnxruntime error) is that
frame's row, with `status: "failed"` and the error, never the batch's: the run goes on.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
from pathlib import Path

import numpy as np

from rtvla_edge.core.errors import LogFormatError, WorkerMismatchError
from rtvla_edge.fleet.logs import bundle_manifest_sha256, result_key
from rtvla_edge.offline.explain import explain_frame, replay_error
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.log_reader import FrameBound, decode_frame, read_frame_bytes
from rtvla_edge.runtime.session import SessionConfig

ROW_FORMAT = "rtvla-edge/explain-row"


class FrameExplainer:
    def __init__(self, *, bundle: str, bundle_sha256: str, max_new_tokens: int | None = None,
                 providers: tuple[str, ...] = ("cpu",), allow_downgrade: bool = False, threads: int = 1,
                 trusted_keys: tuple[bytes, ...] | None = None):
        found = bundle_manifest_sha256(bundle)
        if found != bundle_sha256:
            raise WorkerMismatchError(f"worker on {socket.gethostname()}: bundle {bundle} has manifest sha256 "
                                      f"{found[:16]}..., the driver's has {bundle_sha256[:16]}...; every node must "
                                      f"see the same bundle at that path")
        self.bundle_sha256, self.max_new_tokens = bundle_sha256, max_new_tokens
        self.runner = DrivingRunner(bundle, providers=tuple(providers), allow_downgrade=allow_downgrade,
                                    threads=threads, warmup=0, session_config=SessionConfig(spin=False),
                                    trusted_keys=trusted_keys)  # the hash above proves the driver's bundle, not a trusted one
        self.language = LanguageRunner(self.runner.bundle, SessionConfig(
            providers=tuple(providers), allow_downgrade=allow_downgrade, threads=threads, spin=False))
        self.worker = f"{socket.gethostname()}:{os.getpid()}"
        self.frame_bound = FrameBound.of(self.runner.bundle.manifest["camera"])

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        rows = [json.dumps(self.explain(json.loads(str(item)))) for item in batch["item"]]
        return {"row": np.array(rows, dtype=object)}

    def explain(self, item: dict) -> dict:
        """One item's row: its identity, then the explanation or the error that stopped it."""
        row = {
            "format": ROW_FORMAT,
            "key": result_key(item["log_sha256"], item["frame_index"], self.bundle_sha256, self.max_new_tokens),
            "log": item["log"], "log_sha256": item["log_sha256"], "frame_index": item["frame_index"],
            "frame_id": item["frame_id"], "bundle_manifest_sha256": self.bundle_sha256,
            "max_new_tokens": self.max_new_tokens, "timestamp": item["timestamp"], "speed_mps": item["speed"],
            "target_points": item["target_points"], "worker": self.worker,
        }
        try:
            frame = self._read_frame(item)
            explanation = explain_frame(self.runner, self.language, frame, item["speed"],
                                        np.asarray(item["target_points"], np.float64),
                                        max_new_tokens=self.max_new_tokens)
        except Exception as exc:  # noqa: BLE001  one frame's failure is its row, whatever raised it
            return {**row, "status": "failed", "error": f"{type(exc).__name__}: {exc}"}
        logged = np.asarray(item["logged_path"], np.float64) if item["logged_path"] is not None else None
        plan = explanation.plan
        return {
            **row, "status": "ok", "error": None,
            "tokens": explanation.tokens, "text": explanation.text,
            "path": plan.path.astype(np.float64).tolist(),
            "speed_waypoints": plan.speed_waypoints.astype(np.float64).tolist(),
            "replay_error_m": replay_error(logged, plan),
            "prefill_ms": round(explanation.prefill_ms, 3),
            "decode_ms_per_token": round(float(np.mean(explanation.token_ms)), 3) if explanation.token_ms else None,
        }

    def _read_frame(self, item: dict) -> np.ndarray:
        path = Path(item["image_file"])
        data = read_frame_bytes(path, item["where"], self.frame_bound)
        found = hashlib.sha256(data).hexdigest()
        if found != item["image_sha256"]:
            raise LogFormatError(f"{item['where']}.image: {path} has sha256 {found[:16]}... on this worker, the "
                                 f"driver hashed {item['image_sha256'][:16]}...; the log changed or differs per node")
        return decode_frame(data, path, item["where"], self.frame_bound)
