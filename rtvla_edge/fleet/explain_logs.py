"""`rtvla-edge explain LOG_DIR... --out results.jsonl`: explain many recorder dumps, resumably, here or on Ray.

    logs --plan_log (check, hash)--> (log, frame) items --skip keys in the results file-->
         run_batches(FrameExplainer) --rows--> ResultsFile.append --> summary

Everything that can be checked before work starts is: the bundle's hashes, every log's index and
frame files, the results file's rows. Then only the frames without a row run.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from typing import Callable, Sequence

from rtvla_edge.core.errors import FleetError, InputError
from rtvla_edge.fleet.engine import EngineOptions, run_batches
from rtvla_edge.fleet.explainer import FrameExplainer
from rtvla_edge.fleet.logs import (
    bundle_manifest_sha256,
    frame_item,
    plan_log,
    result_key,
)
from rtvla_edge.fleet.results import ResultsFile
from rtvla_edge.runtime.log_reader import FrameBound
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.signature import raw_public_keys


@dataclass(frozen=True)
class FleetSummary:
    results: str
    logs: int
    frames: int  # selected over all logs
    done: int  # explained in this run
    failed: int  # failed in this run (their rows record why)
    skipped: int  # already in the results file (ok or failed) or repeated in the input
    seconds: float
    engine: str
    workers: int
    threads_per_worker: int
    repaired_bytes: int  # a torn last line an interrupted run left, cut before appending
    retried_failed: int  # failed rows dropped by retry_failed to run again

    @property
    def frames_per_s(self) -> float:
        return (self.done + self.failed) / self.seconds if self.seconds > 0 else 0.0

    def to_json(self) -> dict:
        return {**self.__dict__, "frames_per_s": round(self.frames_per_s, 3)}


def explain_logs(log_dirs: Sequence[str | os.PathLike], bundle: str | os.PathLike, out: str | os.PathLike, *,
                 engine: EngineOptions = EngineOptions(), frames: list[tuple[int, int]] | None = None,
                 max_new_tokens: int | None = None, providers: tuple[str, ...] = ("cpu",),
                 allow_downgrade: bool = False, retry_failed: bool = False, progress: Callable[[str], None] | None = None,
                 on_rows: Callable[[list[dict]], None] | None = None,
                 worker: type[FrameExplainer] = FrameExplainer, trusted_keys=None) -> FleetSummary:
    """Explain the selected frames of every log into `out`, skipping those it already holds.

    `on_rows` sees each batch of rows just after they are on disk (a progress hook; raising from it
    stops the run cleanly, as an interrupt would). `worker` is the worker class, a FrameExplainer
    or a subclass of it (one that post-processes rows, or one that dies on purpose in a test).
    `trusted_keys`: the bundle must be signed by one of them, here and on every worker; workers get
    the keys themselves (raw bytes), so a node needs no key file of its own.
    """
    if not log_dirs:
        raise InputError("explain: expected at least one LOG_DIR")
    if max_new_tokens is not None and (isinstance(max_new_tokens, bool) or not isinstance(max_new_tokens, int)
                                       or max_new_tokens < 1):
        raise InputError(f"max_new_tokens: expected an int >= 1, found {max_new_tokens!r}")
    engine.check()
    # The keys read once: the driver checks the signature with exactly the bytes the workers get.
    worker_keys = None if trusted_keys is None else raw_public_keys(trusted_keys)
    opened = open_bundle(bundle, worker_keys)  # every hash (and the signature) checked before any work
    bundle_sha256 = bundle_manifest_sha256(bundle)
    bound = FrameBound.of(opened.manifest["camera"])
    logs = [plan_log(directory, frames, bound) for directory in log_dirs]
    start = time.perf_counter()
    with ResultsFile(out, retry_failed=retry_failed) as results:
        items, planned, skipped = [], set(), 0
        for log in logs:
            for position in log.selected:
                key = result_key(log.sha256, position, bundle_sha256, max_new_tokens)
                if key in results or key in planned:  # done before, or the same log given twice
                    skipped += 1
                    continue
                planned.add(key)
                items.append({"key": key, "item": json.dumps(frame_item(log, position))})
        if progress:
            progress(f"explain: {len(logs)} log(s), {len(items) + skipped} frame(s): {skipped} already in {out}, "
                     f"{len(items)} to do on the {engine.engine} engine")
        worker_kwargs = {"bundle": str(bundle), "bundle_sha256": bundle_sha256, "max_new_tokens": max_new_tokens,
                         "providers": tuple(providers), "allow_downgrade": allow_downgrade,
                         "trusted_keys": worker_keys}
        done = failed = 0
        pending = set(planned)
        for batch in run_batches(items, worker, worker_kwargs, engine, progress):
            rows = [json.loads(str(row)) for row in batch["row"]]
            written = results.append(rows)
            pending.difference_update(row["key"] for row in rows)
            failed += sum(row["status"] == "failed" for row in written)
            done += sum(row["status"] == "ok" for row in written)
            if progress:
                elapsed = time.perf_counter() - start
                progress(f"explain: {done + failed}/{len(items)} frames ({failed} failed), "
                         f"{(done + failed) / elapsed:.2f} frames/s")
            if on_rows:
                on_rows(written)
        if pending:
            raise FleetError(f"explain: {len(pending)} frame(s) came back without a row (rows written so far are "
                             f"kept in {out}); rerun to do the rest")
        return FleetSummary(str(out), len(logs), len(items) + skipped, done, failed, skipped,
                            time.perf_counter() - start, engine.engine, engine.workers, engine.threads,
                            results.repaired_bytes, results.retried)
