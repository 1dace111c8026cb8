"""What DrivingRunner's output check (`Plan.output_error`: finite, within 1 km) costs per frame.

    python benchmarks/plan_check_cost.py [--bundle DIR] [--threads N] [--iterations 200]

Side by side in one run: `check_waypoints` alone on a step's (20, 2) and (10, 2) outputs, and whole
`runner.step` calls on a raw CARLA frame (BGRA 1024x512); medians after warm-up, and the check as a
fraction of the step. Default bundle: the cached rtvla-small ($RTVLA_BENCH_DIR); `--bundle` takes
another (the tests' tiny one makes the fraction as large as it gets).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import cv2
import numpy as np

from _bundle import default_bundle
from _stamp import format_stamp, stamp
from rtvla_edge.core.scenes import synthetic_frame
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.runtime.driving import DrivingRunner, check_waypoints
from rtvla_edge.runtime.session import physical_cores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="bundle directory (default: the cached rtvla-small bundle)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--iterations", type=int, default=200)
    args = parser.parse_args()
    bundle = args.bundle or default_bundle()
    threads = args.threads or physical_cores()
    runner = DrivingRunner(bundle, threads=threads, warmup=5, deadline_ms=1e9)
    frame = cv2.cvtColor(synthetic_frame(0), cv2.COLOR_BGR2BGRA)
    targets = np.array([[12.0, 0.4], [30.0, -2.0]])
    step_ms, check_us = [], []
    contention = CpuContention().start()
    for _ in range(args.iterations):
        t0 = time.perf_counter()
        plan = runner.step(frame, 6.5, targets)
        t1 = time.perf_counter()
        for _ in range(100):  # one call is below the timer's resolution
            check_waypoints(plan.path, plan.speed_waypoints)
        t2 = time.perf_counter()
        step_ms.append((t1 - t0) * 1e3)
        check_us.append((t2 - t1) / 100 * 1e6)
    step, check = statistics.median(step_ms), statistics.median(check_us)
    load = contention.stop()["others_cpu_share"]
    print(format_stamp(stamp(threads=threads, providers=runner.status.in_use)))
    print(f"other processes' share of the CPU during the run: {load:.0%}" if load is not None else "")
    print(f"{runner.bundle.manifest['model']['profile']}, {args.iterations} iterations after warm-up, medians:")
    print(f"  runner.step (raw BGRA 1024x512 frame)  {step:9.3f} ms")
    print(f"  check_waypoints (path + speed)         {check:9.2f} us  = {100 * check / 1e3 / step:.3f} % of the step")


if __name__ == "__main__":
    sys.exit(main())
