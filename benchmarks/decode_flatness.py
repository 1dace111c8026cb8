"""Per-token decode latency at positions 1..100 of a commentary: it must stay flat.

    python benchmarks/decode_flatness.py [--bundle DIR] [--tokens 100] [--iters 5] [--json]

With a KV cache a step feeds one id and reads one more cache row than the step before, so its time
must not grow with position (as SimLingo's as-shipped decoding does, re-reading the whole sequence).
Each timed run is a `LanguageRunner.generate` of 1 + N steps (the prefill, then N decode steps),
timed by `rtvla_edge.profiling`'s harness, which keeps every step's time; per position the median
over runs. The figure: median of the last 10 positions / median of the first 10 (flat: within
10 %), the slope of a least-squares line through all N, in microseconds per position, and the
positions more than 10 % away from the median of all of them (a slow start shows up here).
`decode_floor.py` relates the same per-token time to this machine's memory bandwidth.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from _language import open_language
from _stamp import format_stamp, stamp
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.profiling.timing import measure

FLAT_WITHIN = 0.10
EDGE = 10  # positions averaged at each end


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="bundle directory (default: the cached rtvla-small bundle)")
    parser.add_argument("--tokens", type=int, default=100, help=f"decode positions after the prefill (>= {2 * EDGE})")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads (default: physical cores)")
    parser.add_argument("--iters", type=int, default=5, help="timed commentaries")
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    args = parser.parse_args()
    if args.tokens < 2 * EDGE:
        parser.error(f"--tokens: at least {2 * EDGE}")
    bundle, threads, runner, visual = open_language(args.bundle, args.threads)

    def commentary():
        return {"token_ms": runner.generate(visual, args.tokens + 1, stop_ids=()).token_ms}

    contention = CpuContention().start()
    timing = measure(commentary, warmup=1, iters=args.iters)
    per_position = np.median(np.reshape(timing.parts["token_ms"], (args.iters, args.tokens)), axis=0)
    early, late = float(np.median(per_position[:EDGE])), float(np.median(per_position[-EDGE:]))
    slope_us = float(np.polyfit(np.arange(1, args.tokens + 1), per_position, 1)[0] * 1e3)
    typical = float(np.median(per_position))
    off = [i + 1 for i, v in enumerate(per_position) if abs(v / typical - 1) > FLAT_WITHIN]
    record = {
        "stamp": stamp(threads=threads, providers=runner.status[1].in_use, bundle=str(bundle.root),
                       profile=bundle.manifest["model"]["profile"], machine_load=contention.stop()),
        "first_positions_ms": early,
        "last_positions_ms": late,
        "late_over_early": late / early,
        "flat": abs(late / early - 1) <= FLAT_WITHIN,
        "slope_us_per_position": slope_us,
        "median_ms": typical,
        "positions_off_median": off,  # more than FLAT_WITHIN from the median of all positions
        "per_position_ms": per_position.tolist(),
        "raw": timing.to_json(),
    }
    if args.json:
        print(json.dumps(record, indent=2))
        return
    print(format_stamp(record["stamp"]))
    print(f"{record['stamp']['profile']} decode, batch 1, per-position medians over {args.iters} commentaries "
          f"of {args.tokens} tokens:")
    print(f"  positions 1-{EDGE}: {early:.2f} ms, {args.tokens - EDGE + 1}-{args.tokens}: {late:.2f} ms "
          f"-> {record['late_over_early']:.3f}x ({'flat' if record['flat'] else 'NOT flat'}, within {FLAT_WITHIN:.0%})")
    print(f"  least-squares slope: {slope_us:+.2f} us per position")
    shown = ", ".join(f"{i} ({per_position[i - 1]:.2f} ms)" for i in off[:12]) + (" ..." if len(off) > 12 else "")
    print(f"  positions more than {FLAT_WITHIN:.0%} from the median {typical:.2f} ms: {shown or 'none'}")


if __name__ == "__main__":
    sys.exit(main())
