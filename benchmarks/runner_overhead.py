"""What DrivingRunner.step costs on top of the graph: preprocessing, input checks, output handling.

    python benchmarks/runner_overhead.py [--bundle DIR] [--threads N] [--iterations 50] [--json]

On the default student (rtvla-small, exported once into $RTVLA_BENCH_DIR), one raw CARLA frame
(BGRA 1024x512) goes through `runner.step`, and the same frame, preprocessed once beforehand, goes
through a bare `session.run` of the same session: interleaved, one of each per iteration, so both
see the same machine state. Reported: medians after warm-up, and the overhead

    median over iterations of (step - bare run)    ms, and as a fraction of the bare run (target <= 5 %)

Paired differences, not the difference of two medians: on a shared machine two runs of the same
graph a few hundred ms apart differ by more than the overhead, and pairing cancels what they share.

The runner binds its buffers to an IO binding, so part of the difference is the binding's saving
on output copies, which makes the overhead slightly smaller than preprocessing + checks alone; the
per-part medians (preprocessing alone; step minus its own graph time) are printed beside it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import cv2
import numpy as np

from _bundle import default_bundle
from _stamp import format_stamp, stamp
from rtvla_edge.core.scenes import synthetic_frame
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.preprocess import Preprocessor
from rtvla_edge.runtime.session import physical_cores

TARGET_FRACTION = 0.05


def measure(runner: DrivingRunner, iterations: int) -> dict[str, list[float]]:
    frame = cv2.cvtColor(synthetic_frame(0), cv2.COLOR_BGR2BGRA)  # CARLA's camera: BGRA 1024x512
    speed, targets = 6.5, np.array([[12.0, 0.4], [30.0, -2.0]])
    preprocess = Preprocessor(runner.bundle.config["preprocess"])
    feed = {"image": preprocess(frame).copy(), "speed": np.array([[speed]], np.float32),
            "target_points": targets[None].astype(np.float32)}
    names = [o.name for o in runner.session.get_outputs()]
    times = {"step": [], "bare_run": [], "step_graph": [], "step_own": [], "preprocess": []}
    for _ in range(3):  # the bare run's own warm-up (the runner warmed up when it opened)
        runner.session.run(names, feed)
    for _ in range(iterations):
        t0 = time.perf_counter()
        plan = runner.step(frame, speed, targets)
        t1 = time.perf_counter()
        runner.session.run(names, feed)
        t2 = time.perf_counter()
        preprocess(frame)
        t3 = time.perf_counter()
        times["step"].append((t1 - t0) * 1e3)
        times["bare_run"].append((t2 - t1) * 1e3)
        times["preprocess"].append((t3 - t2) * 1e3)
        times["step_graph"].append(plan.inference_ms)
        times["step_own"].append(plan.latency_ms - plan.inference_ms)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="bundle directory (default: the cached rtvla-small bundle)")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads (default: physical cores)")
    parser.add_argument("--iterations", type=int, default=50, help="timed iterations after warm-up (>= 50)")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    args = parser.parse_args()
    if args.iterations < 50:
        parser.error("--iterations: at least 50, or the medians say little")
    bundle = args.bundle or default_bundle()
    threads = args.threads or physical_cores()
    runner = DrivingRunner(bundle, threads=threads, warmup=args.warmup, deadline_ms=1e9)
    times = measure(runner, args.iterations)
    medians = {name: statistics.median(values) for name, values in times.items()}
    overhead = statistics.median(a - b for a, b in zip(times["step"], times["bare_run"]))
    record = {
        "stamp": stamp(threads=threads, providers=runner.status.in_use, bundle=str(bundle),
                       profile=runner.bundle.manifest["model"]["profile"], iterations=args.iterations),
        "median_ms": medians,
        "overhead_ms": overhead,
        "difference_of_medians_ms": medians["step"] - medians["bare_run"],
        "overhead_fraction": overhead / medians["bare_run"],
        "own_fraction": medians["step_own"] / medians["step_graph"],
        "target_fraction": TARGET_FRACTION,
        "raw_ms": times,
    }
    if args.json:
        print(json.dumps(record, indent=2))
        return
    m = medians
    print(format_stamp(record["stamp"]))
    print(f"{record['stamp']['profile']}, {args.iterations} iterations after warm-up, medians:")
    print(f"  step (raw BGRA 1024x512 frame -> Plan)   {m['step']:9.3f} ms")
    print(f"  bare session.run (preprocessed input)    {m['bare_run']:9.3f} ms")
    print(f"  difference of the medians                {record['difference_of_medians_ms']:9.3f} ms")
    print(f"  overhead: median of (step - bare run)    {overhead:9.3f} ms  "
          f"{100 * record['overhead_fraction']:5.2f} % of the graph (target <= {100 * TARGET_FRACTION:.0f} %)")
    print(f"  of which preprocessing alone             {m['preprocess']:9.3f} ms")
    print(f"  step's own work (latency - its graph)    {m['step_own']:9.3f} ms  "
          f"{100 * record['own_fraction']:5.2f} % of its graph time {m['step_graph']:.3f} ms")
    verdict = "PASS" if record["overhead_fraction"] <= TARGET_FRACTION else "FAIL"
    print(f"{verdict}: overhead {100 * record['overhead_fraction']:.2f} % (target <= {100 * TARGET_FRACTION:.0f} %)")


if __name__ == "__main__":
    sys.exit(main())
