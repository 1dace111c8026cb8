"""The driving graph at int8 (static QDQ, sensitivity-swept) against fp32, and the PyTorch bf16 peer.

    flock /work/coord/heavy.lock python benchmarks/driving_int8.py [--bundle DIR --ckpt CKPT]
        [--threads 2] [--runs 30] [--calibration-samples 32] [--reference-samples 8] [--json]

One process: the bundle's fp32 driving graph is quantized by `quantize_driving_int8` (calibrated
on seeded scenes at CALIBRATION_SEED, judged on parity's seeds 0..N-1), then fp32 and int8 are
timed interleaved (run fp32, run int8, repeat; spinning off, so neither pool steals the other's
cores), each the graph run alone on one preprocessed frame. The figure: fp32 median / int8 median.
fp32 and int8 are timed again with denormals flushed to zero (onnxruntime's session.set_denormal_as_zero,
a runtime setting, not part of the graph): the driving LM's causal softmax produces denormals
where MLAS runs its AVX-512 exp (its AVX2 kernel returns 0 for the masked entries).
Then, where the CPU has AMX-BF16, the same checkpoint under `torch.compile` + bf16 autocast, timed
after the onnxruntime runs (interleaved, torch's OpenMP pool and onnxruntime's threads compete).
Path errors are the int8 graph's against the fp32 graph in metres, on the reference frames.
Where this CPU's int8 kernels saturate 8-bit weights (AVX2 without VNNI: runtime/cpu.py), the pass
is run a second time with 8-bit weights, as a VNNI/AMX machine makes the graph, and that graph is
timed and measured here too: what running such a bundle on this CPU would give.
Default bundle and checkpoint: benchmarks/_bundle.py's rtvla-small (a random init: the errors
measure what quantization changes, not driving quality).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _bundle import bench_dir, default_bundle, progress
from _stamp import format_stamp, stamp
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.quantize.calibration import calibration_feeds
from rtvla_edge.quantize.candidates import cpu_session
from rtvla_edge.quantize.driving import prepare_fp32, quantize_driving_int8
from rtvla_edge.runtime.cpu import cpu_int8_support, saturates_8bit_weights
from rtvla_edge.runtime.manifest import open_bundle

MIN_RUNS = 20


def interleaved_ms(sessions: dict, feed: dict, runs: int, warmup: int = 3) -> dict[str, list[float]]:
    for session in sessions.values():
        for _ in range(warmup):
            session.run(None, feed)
    times = {name: [] for name in sessions}
    for _ in range(runs):
        for name, session in sessions.items():
            start = time.perf_counter()
            session.run(None, feed)
            times[name].append((time.perf_counter() - start) * 1e3)
    return times


def torch_bf16_peer(checkpoint: Path, feed: dict, threads: int, runs: int, cpu: dict) -> dict:
    """torch.compile + bf16 autocast of the same student, or the reason it was not timed."""
    if not cpu["amx_bf16"]:
        return {"skipped": "this CPU has no AMX-BF16: bf16 autocast would run emulated, not as the peer "
                           "the issue compares against"}
    try:
        import torch
    except ModuleNotFoundError:
        return {"skipped": "torch is not installed (pip install 'rtvla-edge[export]')"}
    from rtvla_edge.models.checkpoint import load_checkpoint

    torch.set_num_threads(threads)
    model = load_checkpoint(checkpoint).model.eval()
    inputs = tuple(torch.from_numpy(feed[name]) for name in ("image", "speed", "target_points"))
    compiled = torch.compile(model)
    started = time.perf_counter()
    times = []
    try:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            for i in range(3 + runs):
                start = time.perf_counter()
                compiled(*inputs)
                if i >= 3:
                    times.append((time.perf_counter() - start) * 1e3)
                elif i == 0:
                    compile_s = time.perf_counter() - started
    except Exception as exc:  # inductor needs a C++ toolchain; a peer that cannot run is reported, not fatal
        return {"skipped": f"torch.compile failed: {type(exc).__name__}: {str(exc)[:300]}"}
    return {"p50_ms": float(np.median(times)), "min_ms": float(np.min(times)), "compile_s": round(compile_s, 1),
            "torch": torch.__version__}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="bundle directory (default: the cached rtvla-small bundle)")
    parser.add_argument("--ckpt", help="its checkpoint, for the torch peer (default: the cached rtvla-small one)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=30, help=f"timed runs of each graph (>= {MIN_RUNS})")
    parser.add_argument("--calibration-samples", type=int, default=32)
    parser.add_argument("--reference-samples", type=int, default=8)
    parser.add_argument("--max-path-error", type=float, default=None, help="metres (default: the recipe's)")
    parser.add_argument("--keep-int8", help="also write the int8 graph here")
    parser.add_argument("--no-torch", action="store_true", help="skip the torch.compile bf16 peer")
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    parser.add_argument("--save", help="also write the record as JSON to this file")
    args = parser.parse_args()
    if args.runs < MIN_RUNS:
        parser.error(f"--runs: at least {MIN_RUNS}")
    if (args.bundle is None) != (args.ckpt is None):
        parser.error("--bundle and --ckpt go together (the torch peer needs the bundle's own checkpoint)")
    bundle = open_bundle(args.bundle or default_bundle())
    checkpoint = Path(args.ckpt) if args.ckpt else bench_dir() / "rtvla-small.pt"
    cpu = cpu_int8_support()

    contention = CpuContention().start()
    calibration = calibration_feeds(bundle.manifest, images_dir=None, samples=args.calibration_samples)
    reference = calibration_feeds(bundle.manifest, images_dir=None, samples=args.reference_samples, seed=0)
    import onnx

    with tempfile.TemporaryDirectory() as tmp:
        int8_path = Path(args.keep_int8) if args.keep_int8 else Path(tmp) / "driving.int8.onnx"
        progress(f"quantizing {bundle.path('driving')} ({args.calibration_samples} calibration frames, "
                 f"judged on {args.reference_samples} reference frames)")
        recipe = quantize_driving_int8(bundle.path("driving"), int8_path, calibration, reference_feeds=reference,
                                       max_path_error_m=args.max_path_error, threads=args.threads)
        saturating = saturates_8bit_weights(cpu)
        if saturating:
            # The graph a VNNI/AMX machine would make (8-bit weights), every node int8 (an unbounded
            # budget skips the sweep), measured on this CPU's saturating kernels: the runtime refuses
            # it here (runtime/cpu.py), and this row says why.
            progress("this CPU's int8 kernels saturate 8-bit weights: also quantizing with them, every node int8")
            recipe_8bit = quantize_driving_int8(bundle.path("driving"), Path(tmp) / "driving.int8-8bit.onnx",
                                                calibration, reference_feeds=reference, max_path_error_m=1e6,
                                                threads=args.threads, reduce_range=False)
        # fp32 with the recipe's fp32 rewrites alone (fused RoPE and RMSNorm): how much of the
        # speedup is the rewrites and how much is int8.
        prepared_with = prepare_fp32(bundle.path("driving"), Path(tmp) / "prepared.onnx")
        graphs = {"fp32": onnx.load(bundle.path("driving")), "fp32_prepared": onnx.load(Path(tmp) / "prepared.onnx"),
                  "int8": onnx.load(int8_path)}
        if saturating:
            graphs["int8_8bit"] = onnx.load(Path(tmp) / "driving.int8-8bit.onnx")
        sessions = {name: cpu_session(graph, args.threads) for name, graph in graphs.items()}
        # The same graphs with denormals flushed to zero (see cpu_session): a runtime setting.
        sessions.update({f"{name}_ftz": cpu_session(graphs[name], args.threads, flush_denormals=True)
                         for name in ("fp32", "int8")})
        del graphs
    progress(f"timing {', '.join(sessions)}, interleaved, {args.runs} runs each")
    times = interleaved_ms(sessions, reference[0], args.runs)
    del sessions
    peer = {"skipped": "--no-torch"} if args.no_torch else torch_bf16_peer(checkpoint, reference[0], args.threads,
                                                                         args.runs, cpu)
    fp32_ms, prepared_ms, int8_ms = (float(np.median(times[name])) for name in ("fp32", "fp32_prepared", "int8"))
    fp32_ftz_ms, int8_ftz_ms = (float(np.median(times[name])) for name in ("fp32_ftz", "int8_ftz"))
    record = {
        "stamp": stamp(threads=args.threads, providers=["CPUExecutionProvider"], precision="fp32 vs int8",
                       cpu_int8=cpu, bundle=str(bundle.root), profile=bundle.manifest["model"]["profile"],
                       trained=bundle.manifest["model"]["trained"], machine_load=contention.stop()),
        "fp32_p50_ms": fp32_ms, "fp32_prepared_p50_ms": prepared_ms, "int8_p50_ms": int8_ms,
        "speedup_int8_over_fp32": fp32_ms / int8_ms, "speedup_int8_over_fp32_prepared": prepared_ms / int8_ms,
        "fp32_ftz_p50_ms": fp32_ftz_ms, "int8_ftz_p50_ms": int8_ftz_ms, "speedup_int8_over_fp32_ftz": fp32_ftz_ms / int8_ftz_ms,
        "speedup_int8_ftz_over_fp32": fp32_ms / int8_ftz_ms,
        "fp32_prepared_with": prepared_with,
        "ms": times,
        "torch_compile_bf16": peer,
        "recipe": recipe,
        "int8_8bit_weights": {"p50_ms": float(np.median(times["int8_8bit"])), "errors": recipe_8bit["errors"]}
        if saturating else {"skipped": f"this CPU's int8 path ({cpu['int8_fast_path']}) accumulates in int32: "
                                       f"8-bit weights are what it runs"},
    }
    if args.save:
        Path(args.save).write_text(json.dumps(record, indent=2) + "\n")
    if args.json:
        print(json.dumps(record, indent=2))
        return
    report(record, args)


def described(errors: dict) -> str:
    return (f"path max {errors['path_max_m']:.4f} m, p99 {errors['path_p99_m']:.4f} m; speed waypoints max "
            f"{errors['speed_max_m']:.4f} m, p99 {errors['speed_p99_m']:.4f} m; visual-token "
            f"cosine min {errors['visual_cosine_min']:.5f}")


def report(record: dict, args) -> None:
    s, recipe, errors = record["stamp"], record["recipe"], record["recipe"]["errors"]
    load = s["machine_load"]["others_cpu_share"]
    print(format_stamp(s))
    print(f"int8 path: {s['cpu_int8']['int8_fast_path']} (AMX-INT8 {s['cpu_int8']['amx_int8']}, AVX-512 VNNI "
          f"{s['cpu_int8']['avx512_vnni']}, AVX-VNNI {s['cpu_int8']['avx_vnni']}, AVX2 {s['cpu_int8']['avx2']})")
    if load is not None:
        print(f"other processes' share of the CPU during the run: {load:.0%}")
    trained = "trained" if s["trained"] else "a random init, untrained"
    print(f"{s['profile']} driving graph ({trained}), batch 1, {args.threads} threads, medians of {args.runs} "
          f"interleaved runs:")
    print(f"  onnxruntime fp32        {record['fp32_p50_ms']:8.1f} ms/frame   (the bundle's graph)")
    print(f"  onnxruntime fp32, fused {record['fp32_prepared_p50_ms']:8.1f} ms/frame   "
          f"{record['fp32_p50_ms'] / record['fp32_prepared_p50_ms']:.2f}x fp32 (the recipe's fp32 rewrites alone: "
          f"RoPE, RMSNorm)")
    print(f"  onnxruntime int8 (QDQ)  {record['int8_p50_ms']:8.1f} ms/frame   {record['speedup_int8_over_fp32']:.2f}x fp32, "
          f"{record['speedup_int8_over_fp32_prepared']:.2f}x fused fp32")
    print("  with denormals flushed to zero (session.set_denormal_as_zero):")
    print(f"  onnxruntime fp32 + FTZ  {record['fp32_ftz_p50_ms']:8.1f} ms/frame   {record['fp32_p50_ms'] / record['fp32_ftz_p50_ms']:.2f}x fp32")
    print(f"  onnxruntime int8 + FTZ  {record['int8_ftz_p50_ms']:8.1f} ms/frame   {record['speedup_int8_ftz_over_fp32']:.2f}x fp32, "
          f"{record['speedup_int8_over_fp32_ftz']:.2f}x fp32 + FTZ")
    peer = record["torch_compile_bf16"]
    if "skipped" in peer:
        print(f"  torch.compile bf16      not timed: {peer['skipped']}")
    else:
        print(f"  torch.compile bf16      {peer['p50_ms']:8.1f} ms/frame   {record['fp32_p50_ms'] / peer['p50_ms']:.2f}x fp32 "
              f"(torch {peer['torch']}, compiled in {peer['compile_s']} s, timed after the onnxruntime runs)")
    print(f"int8 vs fp32 on {recipe['reference_samples']} reference frames: {described(errors)} "
          f"(the fp32 paths reach {errors['path_extent_m']:.2f} m)")
    print(f"  every node int8 (before the sweep kept any fp32): {described(recipe['all_int8_errors'])}")
    eight = record["int8_8bit_weights"]
    if "skipped" in eight:
        print(f"8-bit weights on this CPU: not a separate row: {eight['skipped']}")
    else:
        print(f"the same pass with 8-bit weights (as a VNNI/AMX machine makes it), every node int8, run on this CPU's "
              f"saturating kernels: {eight['p50_ms']:.1f} ms/frame, {described(eight['errors'])} (the runtime "
              f"refuses such a graph here)")
    print(f"recipe: {recipe['weights']}, {recipe['bias_fused_matmuls']} MatMuls with their bias fused; "
          f"prepared: {recipe['prepared_with']}")
    print(f"recipe: {recipe['nodes_int8']} nodes int8 ({', '.join(recipe['op_types'])}), "
          f"{len(recipe['kept_fp32'])} kept fp32 for a {recipe['max_path_error_m']:g} m budget "
          f"(quantized in {recipe['seconds']} s):")
    for kept in recipe["kept_fp32"]:
        print(f"  {kept['node']:36s} {kept['op_type']:8s} weight {kept['weight_shape']}  alone at int8: "
              f"{kept['path_error_m']:.4f} m")


if __name__ == "__main__":
    sys.exit(main())
