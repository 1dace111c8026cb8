"""Export some graphs of a model in a forked child while this process exports the others.

Graph export is single-threaded Python for most of its time (torch.export tracing, the ONNX
translation and onnxscript's rewrites, onnx.checker), so on a 2-core machine the teacher's prefix
graph (InternViT) can be traced beside its decoder (Qwen2) instead of before it.

fork, not spawn: the child shares the model's weights with this process copy-on-write (tracing
reads weights, never writes them), so the teacher's 3.8 GB are not loaded twice. The child runs
torch on one thread, so it never enters an OpenMP parallel region whose worker threads did not
survive the fork. It reports each spec's `external_data` and `metadata` (what `export_graph` fills
in) through a pipe; a failure in the child is an ExportError here, with its message.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

from rtvla_edge.core.errors import ExportError
from rtvla_edge.exporters.onnx_graph import GraphSpec, export_graph


def export_jobs(jobs, directory: Path, opset: int, metadata_props: dict[str, str]) -> None:
    """Export every (module, spec, example args) in this process, one after the other."""
    for module, spec, args in jobs:
        export_graph(module, args, [t.name for t in spec.inputs], spec, directory, opset,
                     {**metadata_props, "rtvla_edge.graph": spec.name})


class ForkedExport:
    """`export_jobs(jobs, ...)` in a forked child; `join()` waits for it and applies its specs."""

    def __init__(self, jobs, directory: Path, opset: int, metadata_props: dict[str, str]):
        self.specs: list[GraphSpec] = [spec for _, spec, _ in jobs]
        read_end, write_end = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: export, report, exit without running this process's cleanup
            os.close(read_end)
            _child(jobs, directory, opset, metadata_props, write_end)
        os.close(write_end)
        self.pid, self._read_end = pid, read_end

    def join(self) -> None:
        with os.fdopen(self._read_end, "rb") as pipe:
            message = pipe.read()
        _, status = os.waitpid(self.pid, 0)
        self.pid = None
        names = ", ".join(spec.file for spec in self.specs)
        if not os.WIFEXITED(status) or os.WEXITSTATUS(status) != 0:
            detail = json.loads(message)["error"] if message else f"the process ended with status {status}"
            raise ExportError(f"graph(s) {names}: exported in a child process, which failed: {detail}")
        for spec, filled in zip(self.specs, json.loads(message)["specs"]):
            spec.external_data, spec.metadata = filled["external_data"], filled["metadata"]

    def kill(self) -> None:
        """Stop the child (this process failed first) and reap it; its files go with the staging directory."""
        if self.pid is not None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(self.pid, 0)
            self.pid = None
            os.close(self._read_end)


def _child(jobs, directory: Path, opset: int, metadata_props: dict[str, str], write_end: int) -> None:
    status, report = 0, {}
    try:
        import torch

        torch.set_num_threads(1)
        export_jobs(jobs, directory, opset, metadata_props)
        report = {"specs": [{"external_data": spec.external_data, "metadata": spec.metadata} for _, spec, _ in jobs]}
    except BaseException as exc:  # noqa: BLE001  (everything, SIGINT included, is reported to the parent)
        status, report = 1, {"error": str(exc) if isinstance(exc, ExportError) else f"{type(exc).__name__}: {exc}"}
    finally:
        try:
            with os.fdopen(write_end, "wb") as pipe:
                pipe.write(json.dumps(report).encode())
        finally:
            os._exit(status)
