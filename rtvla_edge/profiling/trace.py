"""onnxruntime's profiler JSON -> where a graph's time goes, per operator type.

The profiler (SessionOptions.enable_profiling) writes Chrome-trace events: one `model_run` per
`session.run` and one `<node>_kernel_time` event per node execution (`dur` in microseconds, the
operator type in `args.op_name`). Runs the caller calls warm-up are dropped by position; what is
left is summed per operator type. `kernel_share` says how much of the run time the kernels
account for: the rest is the executor itself (input copies, allocation, scheduling).
"""

from __future__ import annotations

import bisect
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from rtvla_edge.core.errors import RtvlaError


@dataclass(frozen=True)
class OpShare:
    op: str
    share: float  # of all kernel time in the kept runs, 0..1
    ms_per_run: float
    nodes: int  # node executions per run


@dataclass(frozen=True)
class TraceSummary:
    file: str
    runs: int  # runs kept (after the skipped warm-up runs)
    run_ms: float  # mean model_run time of the kept runs
    kernel_share: float  # kernel time / run time
    ops: list[OpShare]

    def to_json(self) -> dict:
        return {"file": self.file, "runs": self.runs, "run_ms": self.run_ms, "kernel_share": self.kernel_share,
                "top_ops": [op.__dict__ for op in self.ops]}


def summarize_trace(path: str | Path, skip_runs: int = 0) -> TraceSummary:
    """Per-operator-type time of the runs after the first `skip_runs` in one profiler file."""
    path = Path(path)
    try:
        events = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RtvlaError(f"trace {path}: expected onnxruntime profiler JSON, could not read it ({exc})") from None
    runs = sorted((e for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"), key=lambda e: e["ts"])
    kept = runs[skip_runs:]
    if not kept:
        raise RtvlaError(f"trace {path}: {len(runs)} run(s) recorded, none left after skipping {skip_runs} warm-up run(s)")
    starts, ends = [e["ts"] for e in kept], [e["ts"] + e["dur"] for e in kept]
    time_us, count = defaultdict(float), defaultdict(int)
    for event in events:
        if event.get("cat") != "Node" or not event.get("name", "").endswith("_kernel_time"):
            continue
        i = bisect.bisect_right(starts, event["ts"]) - 1
        if i >= 0 and event["ts"] <= ends[i]:
            op = event.get("args", {}).get("op_name", "?")
            time_us[op] += event["dur"]
            count[op] += 1
    total = sum(time_us.values())
    run_us = sum(e["dur"] for e in kept)
    ops = [OpShare(op, us / total, us / len(kept) / 1e3, count[op] // len(kept))
           for op, us in sorted(time_us.items(), key=lambda item: -item[1])] if total else []
    return TraceSummary(str(path), len(kept), run_us / len(kept) / 1e3, total / run_us if run_us else 0.0, ops)
