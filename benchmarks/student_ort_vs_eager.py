"""The student's driving graph: onnxruntime against PyTorch eager, same checkpoint, same threads.

    python benchmarks/student_ort_vs_eager.py [--bundle DIR --ckpt CKPT] [--threads N] [--iters 20] [--json]

Both get the graph's input (the frame preprocessed once) and are timed by `rtvla_edge.profiling`'s
harness: warm-up runs first, then medians of >= 20 timed runs. onnxruntime's number is the graph
run alone inside `DrivingRunner.step` (`inference_ms`), torch's the forward under inference_mode.
They run one after the other, never interleaved: interleaved, onnxruntime's spinning workers and
torch's OpenMP pool compete for the same cores and torch's runs come out several times slower.
The figure: eager median / onnxruntime median. Default bundle: benchmarks/_bundle.py's rtvla-small.
"""

from __future__ import annotations

import argparse
import json
import sys

from _bundle import bench_dir, default_bundle
from _stamp import format_stamp, stamp
from rtvla_edge.profiling.eager import EagerDriving
from rtvla_edge.profiling.modes import StudentModes
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.profiling.timing import measure
from rtvla_edge.runtime.session import physical_cores
from rtvla_edge.runtime.targets import load_target

MIN_ITERS = 20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="bundle directory (default: the cached rtvla-small bundle)")
    parser.add_argument("--ckpt", help="its checkpoint (default: the cached rtvla-small checkpoint)")
    parser.add_argument("--threads", type=int, default=None, help="threads for both (default: physical cores)")
    parser.add_argument("--iters", type=int, default=MIN_ITERS, help=f"timed runs each (>= {MIN_ITERS})")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    args = parser.parse_args()
    if args.iters < MIN_ITERS:
        parser.error(f"--iters: at least {MIN_ITERS}")
    if (args.bundle is None) != (args.ckpt is None):
        parser.error("--bundle and --ckpt go together (the eager baseline needs the bundle's own checkpoint)")
    bundle = args.bundle or default_bundle()
    checkpoint = args.ckpt or bench_dir() / "rtvla-small.pt"
    threads = args.threads or physical_cores()

    contention = CpuContention().start()
    student = StudentModes(bundle, load_target("cpu"), threads)
    ort = measure(student.vision(), warmup=args.warmup, iters=args.iters).part("inference_ms")
    eager = EagerDriving(checkpoint, student.bundle, student.scene, threads)
    torch = measure(eager.run(), warmup=args.warmup, iters=args.iters).stats
    record = {
        "stamp": stamp(threads=threads, providers=student.driving.status.in_use, bundle=str(bundle),
                       profile=student.bundle.manifest["model"]["profile"], checkpoint_matches_bundle=eager.matches_bundle,
                       machine_load=contention.stop()),
        "onnxruntime_p50_ms": ort.p50_ms,
        "eager_p50_ms": torch.p50_ms,
        "speedup_onnxruntime_over_eager": torch.p50_ms / ort.p50_ms,
        "onnxruntime": ort.to_json(),
        "eager": torch.to_json(),
    }
    if args.json:
        print(json.dumps(record, indent=2))
        return
    load = record["stamp"]["machine_load"]["others_cpu_share"]
    print(format_stamp(record["stamp"]))
    print(f"other processes' share of the CPU during the run: {load:.0%}" if load is not None else "")
    print(f"{record['stamp']['profile']} driving graph, batch 1, medians of {args.iters} runs after {args.warmup} warm-up:")
    print(f"  onnxruntime    {ort.p50_ms:8.1f} ms  (p90 {ort.p90_ms:.1f})")
    print(f"  PyTorch eager  {torch.p50_ms:8.1f} ms  (p90 {torch.p90_ms:.1f})")
    print(f"onnxruntime / eager speedup: {record['speedup_onnxruntime_over_eager']:.2f}x")


if __name__ == "__main__":
    sys.exit(main())
