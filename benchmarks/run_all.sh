#!/usr/bin/env bash
# Run the README's benchmarks one after another (never in parallel: they share 2 cores) and keep
# each one's output, stamp included, under benchmarks/results/. The Table-1 comparison comes from
# `rtvla-edge demo` (or benchmarks/student_vs_teacher.py), which needs the true-size teacher.
set -euo pipefail
cd "$(dirname "$0")"
python=${PYTHON:-../.venv/bin/python}
mkdir -p results
for bench in runner_overhead decode_floor decode_flatness kv_vs_recompute student_ort_vs_eager; do
  echo "== $bench" >&2
  "$python" "$bench.py" "$@" | tee "results/$bench.txt"
done
