"""The student against the teacher, per mode, on the same runtime in one run (the paper's Table 1).

    python benchmarks/student_vs_teacher.py [--bundle DIR] [--teacher DIR | --teacher-profile simlingo]
                                            [--tokens 16] [--iters 10] [--teacher-budget 120] [--json]

A thin front to `rtvla_edge.profiling.harness.run_profile` (what `rtvla-edge profile` runs), printing
only the ratios: teacher p50 / student p50 per mode, from the same report. Default teacher: the
true-size `simlingo` from the artefact cache (`rtvla_edge.exporters.cache`), exported on first use.
"""

from __future__ import annotations

import argparse
import json
import sys

from _bundle import default_bundle
from rtvla_edge.exporters.cache import cached_artefacts
from rtvla_edge.profiling.harness import ProfileOptions, run_profile
from rtvla_edge.profiling.report import stamp_lines

LABELS = {
    "vision_language_vs_shipped": "student V+L vs teacher as shipped V+L (paper, SimLingo on an A100: 7.9x)",
    "vision_language_vs_kv": "student V+L vs teacher KV-cached V+L",
    "vision_vs_teacher_vision": "student vision-only vs teacher vision-only",
    "vision_vs_shipped": "student vision-only vs teacher as shipped V+L (paper, SimLingo on an A100: 44.8x)",
    "teacher_kv_vs_shipped": "teacher KV-cached vs as shipped (the cache alone)",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="student bundle (default: the cached rtvla-small bundle)")
    parser.add_argument("--teacher", help="teacher bundle directory")
    parser.add_argument("--teacher-profile", default="simlingo", help="teacher profile to init and export when no --teacher")
    parser.add_argument("--tokens", type=int, default=16)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--teacher-budget", type=float, default=120.0, help="seconds per teacher mode")
    parser.add_argument("--json", action="store_true", help="print the whole report as JSON")
    args = parser.parse_args()
    progress = lambda message: print(message, file=sys.stderr)  # noqa: E731
    teacher = args.teacher or cached_artefacts(args.teacher_profile, progress=progress).bundle
    report = run_profile(ProfileOptions(bundle=args.bundle or default_bundle(), teacher=teacher, warmup=args.warmup,
                                        iters=args.iters, tokens=args.tokens, threads=args.threads,
                                        teacher_budget_s=args.teacher_budget), progress=progress)
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print("\n".join(stamp_lines(report)))
    for row in report["table"]:
        print(f"  {row['model']:<24} {row['modality']:<16} {row['decoding']:<25} {row['ms_per_frame']:10.1f} ms "
              f"({row['iterations']}/{row['iterations_requested']} runs)")
    for name, label in LABELS.items():
        value = report["speedups"][name]
        print(f"{label}: {'-' if value is None else f'{value:.1f}x'}")
    for note in report["notes"]:
        print(f"note: {note}")


if __name__ == "__main__":
    sys.exit(main())
