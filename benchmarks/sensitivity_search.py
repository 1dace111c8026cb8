"""The int8 pass's keep-fp32 search at several first-group sizes, side by side on one driving graph:
how many nodes it keeps fp32, what the graph then computes, how many graphs it measured and how long
the pass took. Group size 1 is the full per-node sweep the pass ran before (quantize/sensitivity.py).

    python benchmarks/sensitivity_search.py [--bundle DIR] [--group-sizes 1,8,4] [--profile rtvla-small]
        [--calibration-samples 32] [--max-path-error M] [--json] [--save FILE]

The budget is the bundle profile's int8 gate limits, as `rtvla-edge quantize` uses them, and the
frames are the ones it uses: the first 8 calibration frames are the reference. Each size runs the
whole pass (prepare, calibrate, quantize, search, write) in turn, in one process.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from _bundle import default_bundle, progress
from _stamp import format_stamp, stamp
from rtvla_edge.core.profiles import load_profile
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.quantize.calibration import calibration_feeds
from rtvla_edge.quantize.convert import SWEEP_REFERENCE_SAMPLES
from rtvla_edge.quantize.driving import quantize_driving_int8
from rtvla_edge.runtime.cpu import cpu_int8_support
from rtvla_edge.runtime.manifest import open_bundle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="bundle directory (default: the cached rtvla-small bundle)")
    parser.add_argument("--group-sizes", default="1,8,4", help="comma-separated first-group sizes (1 = full sweep)")
    parser.add_argument("--profile", default="rtvla-small", help="whose int8 gate limits are the budget")
    parser.add_argument("--calibration-samples", type=int, default=32)
    parser.add_argument("--max-path-error", type=float, default=None,
                        help="metres, on top of the gate limits (a tighter budget keeps more nodes)")
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    parser.add_argument("--save", help="also write the record as JSON to this file")
    args = parser.parse_args()
    bundle = open_bundle(Path(args.bundle) if args.bundle else default_bundle())
    limits = load_profile(args.profile).gate_limits("int8")
    feeds = calibration_feeds(bundle.manifest, images_dir=None, samples=args.calibration_samples)
    contention = CpuContention().start()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in (int(s) for s in args.group_sizes.split(",")):
            progress(f"group size {size} ...")
            recipe = quantize_driving_int8(bundle.path("driving"), Path(tmp) / f"driving-{size}.onnx", feeds,
                                           reference_feeds=feeds[:SWEEP_REFERENCE_SAMPLES], limits=limits,
                                           max_path_error_m=args.max_path_error, group_size=size)
            search = recipe["sensitivity"]
            rows.append({"group_size": size, "seconds": recipe["seconds"], "kept_fp32": [k["node"] for k in recipe["kept_fp32"]],
                         "evaluations": search.get("evaluations"), "errors": recipe["errors"],
                         "budget": recipe["budget"], "skipped": search.get("skipped")})
            progress(f"  {recipe['seconds']} s, kept {rows[-1]['kept_fp32']}, measured {search.get('evaluations')}")
    record = {"stamp": stamp(threads=2, providers=["CPUExecutionProvider"], precision="int8",
                             machine_load=contention.stop(), cpu_int8=cpu_int8_support()), "bundle": str(bundle.root),
              "calibration_samples": args.calibration_samples, "rows": rows}
    if args.save:
        Path(args.save).write_text(json.dumps(record, indent=1))
    print(json.dumps(record, indent=1) if args.json else report(record))


def report(record: dict) -> str:
    rows = record["rows"]
    lines = [format_stamp(record["stamp"]),
             f"budget {rows[0]['budget']}; {record['calibration_samples']} calibration frames, the first "
             f"{SWEEP_REFERENCE_SAMPLES} the reference; CPU int8: "
             f"{record['stamp'].get('cpu_int8', {}).get('int8_fast_path', 'not recorded')}; other processes' CPU share "
             f"{record['stamp']['machine_load']['others_cpu_share']}; each row one whole pass, in turn"]
    for row in rows:
        e, measured = row["errors"], row["evaluations"] or {}
        lines.append(f"  group size {row['group_size']:>2}: {row['seconds']:7.1f} s, {len(row['kept_fp32']):>2} kept fp32, "
                     f"{measured.get('groups_alone', 0):>3} graphs measured alone + {measured.get('whole_graph', 0):>2} "
                     f"whole; path max {e['path_max_m']:.4f} m, speed p99 {e['speed_p99_m']:.4f} m, "
                     f"visual cosine min {e['visual_cosine_min']:.4f}")
        lines.append(f"      kept: {', '.join(row['kept_fp32']) or '-'}")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
