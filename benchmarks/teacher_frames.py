"""Table 1's teacher rows timed both ways `rtvla-edge profile` can, in one run: every frame whole, and
one shared prefix pass plus each mode's own passes (the demo's default). The ratios to the student
must agree within 10% for the shortcut to stand (the target, fixed before measuring).

    python benchmarks/teacher_frames.py [--student DIR --teacher DIR] [--tokens 8] [--rounds 2]

Without bundles, the demo's cached ones (`rtvla-edge demo` makes them). Rounds alternate the two
ways (whole, shared, whole, shared, ...) so that a drift in the machine's speed meets both; each
figure is the median over its rounds. Results go to benchmarks/results/teacher_frames-<int8 path>.txt.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from _bundle import progress
from _stamp import format_stamp, keep, stamp
from rtvla_edge.profiling.modes import StudentModes, TeacherModes
from rtvla_edge.profiling.timing import StopRule, measure
from rtvla_edge.runtime.cpu import cpu_int8_support
from rtvla_edge.runtime.session import physical_cores
from rtvla_edge.runtime.targets import load_target

TARGET_AGREEMENT = 0.10  # |ratio (shared prefix) / ratio (whole) - 1|, per row
MODES = ("vision", "kv", "shipped")


def one_call_ms(fn) -> float:
    return measure(fn, warmup=0, iters=1).samples_ms[0]


def whole_frames(teacher: TeacherModes, tokens: int) -> dict[str, float]:
    return {"vision": one_call_ms(teacher.vision()),
            "kv": one_call_ms(teacher.vision_language(tokens, use_cache=True)),
            "shipped": one_call_ms(teacher.vision_language(tokens, use_cache=False))}


def shared_prefix_frames(teacher: TeacherModes, tokens: int) -> dict[str, float]:
    prefix = one_call_ms(teacher.prefix())
    return {"vision": prefix + one_call_ms(teacher.vision_after_prefix()),
            "kv": prefix + one_call_ms(teacher.vision_language_after_prefix(tokens, use_cache=True)),
            "shipped": prefix + one_call_ms(teacher.vision_language_after_prefix(tokens, use_cache=False))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--student", type=Path)
    parser.add_argument("--teacher", type=Path)
    parser.add_argument("--tokens", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    if (args.student is None) != (args.teacher is None):
        parser.error("give both --student and --teacher, or neither (the demo's cached bundles)")
    if args.student is None:
        from rtvla_edge.demo.pipeline import STUDENTS, TEACHER, demo_root
        from rtvla_edge.exporters.cache import artefact_dir

        args.student = artefact_dir(STUDENTS[0].profile, STUDENTS[0].seed, demo_root()) / "bundle"
        args.teacher = artefact_dir(TEACHER.profile, TEACHER.seed, demo_root()) / "bundle"
    threads = physical_cores()
    target = load_target("cpu")
    student, teacher = StudentModes(args.student, target, threads), TeacherModes(args.teacher, target, threads)
    record = stamp(threads=threads, providers=["CPUExecutionProvider"], int8_path=cpu_int8_support()["int8_fast_path"])
    progress("student modes (3 warm-up runs, then until the median's 95% interval is within +-2%)")
    stop = StopRule(0.02)
    student_ms = {"vision": measure(student.vision(), warmup=3, iters=20, stop=stop).stats.p50_ms,
                  "vision_language": measure(student.vision_language(args.tokens), warmup=3, iters=20,
                                             stop=stop).stats.p50_ms}
    progress("teacher warm-up")
    teacher.warm_up()
    runs = {"whole": [], "shared prefix": []}
    for round_ in range(args.rounds):
        progress(f"round {round_ + 1}/{args.rounds}: teacher frames whole, then with the shared prefix")
        runs["whole"].append(whole_frames(teacher, args.tokens))
        runs["shared prefix"].append(shared_prefix_frames(teacher, args.tokens))
    medians = {way: {mode: float(np.median([r[mode] for r in rounds])) for mode in MODES} for way, rounds in runs.items()}
    student_of = {"vision": student_ms["vision"], "kv": student_ms["vision_language"],
                  "shipped": student_ms["vision_language"]}
    record["load_average_end"] = os.getloadavg()[0]
    lines = [f"# python benchmarks/teacher_frames.py --tokens {args.tokens} --rounds {args.rounds}", format_stamp(record),
             f"int8 path: {record['int8_path']}; load average at the end {record['load_average_end']:.2f}",
             f"student: vision {student_ms['vision']:,.1f} ms, vision+language {student_ms['vision_language']:,.1f} ms "
             f"({args.tokens} tokens); teacher: median of {args.rounds} round(s) per way", "",
             f"{'teacher mode':<14} {'whole ms':>10} {'shared ms':>10} {'ratio whole':>12} {'ratio shared':>13} "
             f"{'differ':>7}  verdict (|differ| <= {TARGET_AGREEMENT:.0%})"]
    for mode in MODES:
        whole, shared = medians["whole"][mode], medians["shared prefix"][mode]
        ratio_whole, ratio_shared = whole / student_of[mode], shared / student_of[mode]
        differ = ratio_shared / ratio_whole - 1
        lines.append(f"{mode:<14} {whole:>10,.1f} {shared:>10,.1f} {ratio_whole:>11.1f}x {ratio_shared:>12.1f}x "
                     f"{differ:>+7.1%}  {'agree' if abs(differ) <= TARGET_AGREEMENT else 'DIFFER'}")
    lines += ["", "per round (ms): " + "; ".join(
        f"{way} " + ", ".join(f"{mode} {r[mode]:,.0f}" for mode in MODES) for i in range(args.rounds)
        for way, r in ((way, runs[way][i]) for way in runs))]
    text = "\n".join(lines) + "\n"
    keep(text, f"teacher_frames-{record['int8_path']}")


if __name__ == "__main__":
    main()
