"""OpenVINO's CPU plugin as a peer for the driving graph: the bundles' own fp32 and int8 (QDQ)
graphs, run by OpenVINO at its f32 and bf16 inference precisions, side by side with onnxruntime.

    pip install openvino        # a peer only: nothing in rtvla_edge imports it
    python benchmarks/openvino_peer.py [--bundle DIR] [--int8 DIR] [--threads 2] [--rounds 6] [--json]

Why: issue 11's driving goal (int8 >= 3x fp32) is out of onnxruntime 1.32's CPU provider's reach,
because attention stays fp32 there (benchmarks/attention_kernels.py). OpenVINO runs the same
QDQ graph with its own int8 kernels, and with a bf16 hint it runs what is left (attention
included) in bf16 on AMX. This measures how far that gets, and what it costs in metres.

Rows: onnxruntime fp32 and int8 (plain sessions, the runtime's options), OpenVINO fp32 and int8
at INFERENCE_PRECISION_HINT f32 and bf16, all on one seeded scene frame, round by round (medians
of the timed runs after one untimed run per round). Path error: max over the path waypoints of
4 seeded scene frames, against onnxruntime fp32 on the same frames.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from _bundle import bench_dir, default_bundle
from _stamp import format_stamp, stamp
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.runtime.cpu import cpu_int8_support
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.session import SessionConfig, open_session
from rtvla_edge.validate.parity_runs import driving_feed

ACCURACY_FRAMES = 4


def feeds_of(bundle, samples: int) -> list[dict]:
    batch = driving_feed(bundle, samples, None)
    return [{name: value[i:i + 1] for name, value in batch.items()} for i in range(samples)]


def onnxruntime_runner(path: Path, threads: int):
    # Not spinning: a spinning onnxruntime pool would keep a core busy through the OpenVINO rows that
    # follow it in each round. OpenVINO still ran slower in this process than alone (fp32 263-269 ms
    # here, 226 ms in an ad-hoc probe of OpenVINO by itself): these ratios may understate it.
    session, _ = open_session(path, SessionConfig(threads=threads, spin=False))
    return lambda feed: session.run(["path"], feed)[0]


def openvino_runner(path: Path, threads: int, hint: str):
    import openvino

    compiled = openvino.Core().compile_model(str(path), "CPU", {
        "INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": hint, "PERFORMANCE_HINT": "LATENCY"})
    request = compiled.create_infer_request()
    return lambda feed: request.infer(feed)[compiled.output("path")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", help="fp32 bundle (default: the cached rtvla-small bundle)")
    parser.add_argument("--int8", help="int8 bundle (default: benchmarks/precision.py's rtvla-small-int8)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per row per round")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    try:
        import openvino
    except ModuleNotFoundError:
        raise SystemExit("openvino is not installed (pip install openvino): this peer is skipped") from None
    fp32 = open_bundle(args.bundle or default_bundle())
    int8_dir = Path(args.int8) if args.int8 else bench_dir() / f"{fp32.root.name}-int8"
    int8 = open_bundle(int8_dir)  # made by benchmarks/precision.py (or `rtvla-edge quantize`)
    graphs = {"fp32": fp32.path("driving"), "int8": int8.path("driving")}
    rows = {}
    for precision, path in graphs.items():
        rows[f"onnxruntime {precision}"] = onnxruntime_runner(path, args.threads)
    for precision, path in graphs.items():
        for hint in ("f32", "bf16"):
            rows[f"OpenVINO {precision}, {hint} hint"] = openvino_runner(path, args.threads, hint)

    feeds = feeds_of(fp32, ACCURACY_FRAMES)
    reference = [rows["onnxruntime fp32"](feed) for feed in feeds]
    path_error = {name: max(float(np.abs(run(feed) - ref).max()) for feed, ref in zip(feeds, reference))
                  for name, run in rows.items()}

    contention = CpuContention().start()
    samples = {name: [] for name in rows}
    for _ in range(args.rounds):
        for name, run in rows.items():
            run(feeds[0])
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                run(feeds[0])
                samples[name].append((time.perf_counter() - t0) * 1e3)
    medians = {name: statistics.median(v) for name, v in samples.items()}
    record = {"stamp": stamp(threads=args.threads, providers=["CPUExecutionProvider", "OpenVINO CPU"],
                             precision="fp32/int8", machine_load=contention.stop(), openvino=openvino.__version__,
                             cpu_int8=cpu_int8_support()),
              "p50_ms": medians, "path_max_error_m": path_error,
              "bundles": {"fp32": str(fp32.root), "int8": str(int8.root)}}
    if args.json:
        print(json.dumps(record, indent=2))
        return
    print(format_stamp(record["stamp"]))
    print(f"openvino {openvino.__version__}; CPU int8: {record['stamp']['cpu_int8'].get('int8_fast_path')}; other "
          f"processes' CPU share {record['stamp']['machine_load']['others_cpu_share']:.3f}; {args.rounds} rounds x "
          f"{args.repeats} runs per row, medians; path error: max over {ACCURACY_FRAMES} scene frames vs onnxruntime fp32")
    base = medians["onnxruntime fp32"]
    for name, value in medians.items():
        print(f"  {name:<28} {value:8.1f} ms/frame  {base / value:5.2f}x onnxruntime fp32   "
              f"path error max {path_error[name]:.4f} m")


if __name__ == "__main__":
    main()
