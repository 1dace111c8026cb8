"""A driving step on a thread that existed before the runner opened: with onnxruntime's denormal
flag alone, and with the runner also flushing the calling thread (runtime/denormals.py).

    python benchmarks/denormal_threads.py [--bundle DIR] [--threads 2] [--rounds 7] [--steps 5] [--json]

onnxruntime's `session.set_denormal_as_zero` sets FTZ/DAZ on its pool threads and on the thread
that opens the session. Each row here steps the same DrivingRunner on a fresh thread whose FTZ/DAZ
bits are cleared first (what a thread that existed before the open has):
    onnxruntime alone   the bits cleared again after the thread's first (untimed) step, which
                        flushed it: the runner flushes a thread once, so they stay cleared
    runner flushes      the runner sets FTZ/DAZ on its first step there (the default)
Rounds alternate the two; medians of every step after each thread's first. Default bundle: the
cached rtvla-small int8 bundle of benchmarks/precision.py (its driving LM's causal softmaxes are
where denormals arise), else the fp32 one.
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading

import numpy as np

from _bundle import bench_dir, default_bundle
from _stamp import format_stamp, stamp
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.runtime import denormals
from rtvla_edge.runtime.driving import DrivingRunner


def steps_on_a_fresh_thread(runner: DrivingRunner, frame: np.ndarray, steps: int, runner_flushes: bool) -> list[float]:
    times: list[float] = []

    def run():
        denormals.set_this_threads_bits(False)
        for step in range(steps + 1):
            times.append(runner.step(frame, 5.0, [[10.0, 0.0], [30.0, 0.0]]).inference_ms)
            if step == 0 and not runner_flushes:
                # The first step built this thread's lane and flushed it once; undo that, and the
                # runner leaves the thread as it finds it from now on: onnxruntime's flag alone.
                denormals.set_this_threads_bits(False)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    return times[1:]  # the first builds this thread's lane


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if denormals.mxcsr() is None:
        raise SystemExit("this benchmark reads and sets MXCSR: x86-64 Linux only")
    int8 = bench_dir() / "rtvla-small-int8"
    bundle = args.bundle or (int8 if (int8 / "manifest.json").is_file() else default_bundle())
    runner = DrivingRunner(bundle, threads=args.threads, warmup=2)
    camera = runner.bundle.manifest["camera"]
    frame = np.random.default_rng(2).integers(0, 256, (camera["height"], camera["width"], 3), dtype=np.uint8)
    contention = CpuContention().start()
    samples = {"onnxruntime alone": [], "runner flushes": []}
    for _ in range(args.rounds):
        for name in samples:
            samples[name] += steps_on_a_fresh_thread(runner, frame, args.steps, name == "runner flushes")
    medians = {name: statistics.median(v) for name, v in samples.items()}
    record = {"stamp": stamp(threads=args.threads, providers=list(runner.status.in_use),
                             precision=runner.bundle.manifest["precision"], machine_load=contention.stop(),
                             bundle=str(bundle)),
              "p50_ms": medians, "steps": {name: len(v) for name, v in samples.items()}}
    if args.json:
        print(json.dumps(record, indent=2))
        return
    print(format_stamp(record["stamp"]))
    print(f"other processes' CPU share {record['stamp']['machine_load']['others_cpu_share']:.3f}; {bundle}; "
          f"{args.rounds} rounds x {args.steps} steps per row, each on a fresh thread without FTZ/DAZ")
    alone = medians["onnxruntime alone"]
    for name, value in medians.items():
        print(f"  {name:<18} {value:8.1f} ms/frame (driving graph)  {alone / value:.2f}x")


if __name__ == "__main__":
    main()
