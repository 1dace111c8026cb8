#!/usr/bin/env bash
# The GPU half of profiling, for a machine with an NVIDIA GPU (none is available where this was
# written, so everything CUDA/TensorRT is checked here and only here; the pytest GPU tests skip
# elsewhere with a reason).
#
#   benchmarks/gpu_check.sh [OUT_DIR]        from anywhere; results land in OUT_DIR (default ./gpu-check)
#
# Environment knobs:
#   VENV=.venv-gpu       where to install (reused when it already has onnxruntime-gpu)
#   ORT_GPU=onnxruntime-gpu==1.32.0   the GPU wheel (replaces the CPU onnxruntime: same module name)
#   TEACHER=simlingo     teacher profile to profile against; TEACHER= (empty) skips the teacher
#   ITERS=20 TOKENS=16   profile settings
#
# Steps: install; export the tiny and the default student; validate the default one; the GPU
# tests; derive fp16 (cuda target), int8 and int4 bundles; profile all four side by side with cuda and tensorrt (the TensorRT run builds engines into the cache on first
# use, inside its warm-up); print the Table-1 rows of each. Each step prints what it runs.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
out=$(mkdir -p "${1:-gpu-check}" && cd "${1:-gpu-check}" && pwd)
venv=${VENV:-$root/.venv-gpu}
ort_gpu=${ORT_GPU:-onnxruntime-gpu==1.32.0}
teacher=${TEACHER-simlingo}
iters=${ITERS:-20}
tokens=${TOKENS:-16}
export RTVLA_EDGE_CACHE=${RTVLA_EDGE_CACHE:-$out/cache}
run() { echo "+ $*" >&2; "$@"; }

run nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"

if ! "$venv/bin/python" -c "import onnxruntime as o; assert 'CUDAExecutionProvider' in o.get_available_providers()" 2>/dev/null; then
  run python3 -m venv "$venv"
  run "$venv/bin/pip" install -q torch==2.13.0
  run "$venv/bin/pip" install -q -e "$root[export,test]"
  run "$venv/bin/pip" uninstall -q -y onnxruntime
  run "$venv/bin/pip" install -q "$ort_gpu" tensorrt-cu12
fi
cli="$venv/bin/rtvla-edge"
run "$venv/bin/python" -c "import onnxruntime as o; print('onnxruntime', o.__version__, o.get_available_providers())"

for profile in rtvla-tiny rtvla-small; do
  [ -f "$out/$profile.pt" ] || run "$cli" init --profile "$profile" -o "$out/$profile.pt"
  [ -f "$out/$profile/manifest.json" ] || run "$cli" export "$out/$profile.pt" -o "$out/$profile" --samples 2 --force
done
run "$cli" validate "$out/rtvla-small" --ckpt "$out/rtvla-small.pt" --samples 2 > "$out/validate.txt"
tail -n 1 "$out/validate.txt"

(cd "$root" && run "$venv/bin/pytest" -q -rs -m gpu tests/test_profiling.py) | tee "$out/pytest-gpu.txt"

# The precision ladder on the GPU: fp16 (the GPU rung: CPU targets refuse it), int8 and int4 derived from
# the fp32 bundle through the gated path, then profiled side by side with fp32 (one row each).
# The gates themselves run on the CPU provider (the accuracy of the graph, not of a GPU kernel); the
# profile rows are the GPU's. TensorRT runs the contrib ops (MatMulNBits, GatherBlockQuantized, the
# int8 driving graph's MatMulIntegerToFloat) on the CUDA/CPU fallback: the profile lists what ran where.
precision_bundles=("$out/rtvla-small")
for precision in fp16 int8 int4; do
  target=cpu; [ "$precision" = fp16 ] && target=cuda
  [ -f "$out/rtvla-small-$precision/manifest.json" ] || run "$cli" quantize "$out/rtvla-small" -o "$out/rtvla-small-$precision" \
      --precision "$precision" --target "$target" --ckpt "$out/rtvla-small.pt" --samples 2 --force
  precision_bundles+=("$out/rtvla-small-$precision")
done

teacher_args=()
[ -n "$teacher" ] && teacher_args=(--teacher-profile "$teacher")
for provider in cuda tensorrt; do
  run "$cli" profile "${precision_bundles[@]}" "${teacher_args[@]}" --ckpt "$out/rtvla-small.pt" --provider "$provider" \
      --iters "$iters" --tokens "$tokens" --json --markdown "$out/profile-$provider.md" \
      --plot "$out/profile-$provider.png" > "$out/profile-$provider.json"
done

"$venv/bin/python" - "$out" <<'PY'
import json, sys
from pathlib import Path

from rtvla_edge.profiling.report import render_text

out = Path(sys.argv[1])
for provider in ("cuda", "tensorrt"):
    report = json.loads((out / f"profile-{provider}.json").read_text())
    print(f"\n=== {provider}: providers in use {report['stamp']['providers_in_use']} ===")
    print(render_text(report))
PY
