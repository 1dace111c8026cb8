"""The fuzz harness at scale: every loader of a file handed in, N generated inputs each (10,000 by
default), and per loader the inputs accepted, refused (by error type), raising anything untyped (the
property allows none), and the worst CPU seconds, wall seconds and megabytes one input cost.

    python benchmarks/fuzz.py [--examples 10000] [--loaders "manifest,recorder log"] [--json] [--save FILE]

The same loaders, seeds and mutations as the suite's tests/fuzz (200 inputs each there), derandomized:
a run with the same --examples generates the same inputs. Peak memory is the resident set's growth
during one input (Linux /proc/self/clear_refs + VmHWM), so C allocations (opencv, numpy) count.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.fuzz: the harness the suite runs

from _stamp import format_stamp, stamp  # noqa: E402
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402

from rtvla_edge.profiling.stamp import CpuContention  # noqa: E402
from rtvla_edge.runtime.cpu import feature_summary  # noqa: E402
from tests.fuzz.harness import ALL, BOUND_MB, BOUND_S, Tally, Workspace  # noqa: E402


def fuzz(loader, root: Path, examples: int) -> tuple[Tally, float]:
    workspace = Workspace(loader, root)
    workspace.warm_up()
    tally = Tally()

    @settings(max_examples=examples, deadline=None, derandomize=True, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(loader.mutate(workspace.seed))
    def run(data: bytes):
        tally.add(workspace.run(data))

    start = time.perf_counter()
    run()
    return tally, time.perf_counter() - start


def table(rows: list[dict]) -> str:
    lines = ["| loader | examples | accepted | refused (by type) | untyped | max CPU s | max wall s | max MB | run s |",
             "|---|---:|---:|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        refused = ", ".join(f"{name} {n:,}" for name, n in sorted(r["refused"].items(), key=lambda kv: -kv[1]))
        lines.append(f"| {r['loader']} | {r['examples']:,} | {r['accepted']:,} | {refused} | {r['untyped']} | "
                     f"{r['max_cpu_seconds']:.3f} | {r['max_seconds']:.3f} | {r['max_megabytes']:.1f} | "
                     f"{r['wall_seconds']:.0f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=10_000, help="generated inputs per loader")
    parser.add_argument("--loaders", help="comma-separated loader names (default: all)")
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    parser.add_argument("--save", help="also write the record as JSON to this file")
    args = parser.parse_args()
    chosen = [loader for loader in ALL if not args.loaders or loader.name in args.loaders.split(",")]
    contention = CpuContention().start()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n, loader in enumerate(chosen):
            tally, wall = fuzz(loader, Path(tmp) / f"loader-{n}", args.examples)
            refused = {name: count for name, count in tally.results.items() if name not in ("accepted", "untyped")}
            rows.append({"loader": loader.name, "examples": tally.examples, "accepted": tally.results["accepted"],
                         "refused": refused, "untyped": tally.results["untyped"], "untyped_examples": tally.untyped,
                         "max_seconds": tally.max_seconds, "max_cpu_seconds": tally.max_cpu_seconds,
                         "max_megabytes": tally.max_megabytes, "wall_seconds": wall})
            print(f"fuzz: {loader.name}: {tally.examples:,} inputs in {wall:.0f} s", file=sys.stderr)
    import hypothesis

    record = {"stamp": stamp(threads=1, providers=["CPUExecutionProvider"], cpu_features=feature_summary(),
                             hypothesis=hypothesis.__version__, contention=contention.stop(),
                             bounds={"seconds": BOUND_S, "megabytes": BOUND_MB}),
              "loaders": rows}
    if args.save:
        Path(args.save).write_text(json.dumps(record, indent=1))
    if args.json:
        print(json.dumps(record, indent=1))
        return
    print(format_stamp(record["stamp"]))
    others = record["stamp"]["contention"].get("others_cpu_share")
    print(f"cpu features: {record['stamp']['cpu_features']}; hypothesis {hypothesis.__version__}; other processes' "
          f"CPU share {'n/a' if others is None else f'{others:.0%}'}; bounds per input {BOUND_S:g} s of CPU, "
          f"{BOUND_MB:g} MB")
    print(table(rows))
    untyped = sum(r["untyped"] for r in rows)
    print(f"untyped exceptions: {untyped}")
    for r in rows:
        for example in r["untyped_examples"]:
            print(f"  {r['loader']}: {example}")
    over = [r["loader"] for r in rows if r["max_cpu_seconds"] >= BOUND_S or r["max_megabytes"] >= BOUND_MB]
    print(f"inputs over the bounds: {', '.join(over) if over else 'none'}")
    sys.exit(1 if untyped or over else 0)


if __name__ == "__main__":
    main()
