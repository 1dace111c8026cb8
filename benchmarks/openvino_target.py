"""The driving frame per execution target, gated there: onnxruntime and OpenVINO on every precision,
torch.compile + bf16 autocast as the peer, one interleaved run, and issue 22's goals for this CPU kind.

    pip install 'rtvla-edge[openvino]'
    python benchmarks/openvino_target.py [--threads 2] [--rounds 5] [--repeats 3] [--json]

Bundles (rtvla-small at seed 0, made once under the bench dir and reused): the fp32 bundle, and from
it `rtvla-edge quantize --target ...` bundles, each gated on its own target (runtime/gated_targets.py;
the runtime refuses a bundle on OpenVINO at a hint it was not gated at): fp32 on openvino and on
openvino-bf16, int8 on openvino-bf16 and on openvino (each searched on its target,
quantize/candidates.py; its gates ran on onnxruntime too), and int8 for onnxruntime (searched there).

Rows, one DrivingRunner each (what a car runs: checks, preprocessing, inference), stepped in
interleaved rounds (one untimed step per row per round, then --repeats timed ones); onnxruntime on
target cpu-shared (sleeping workers, so no pool spins through the rows after it). The peer row,
torch.compile + bf16 autocast of the same checkpoint on the same preprocessed frame, is timed in the
same rounds where the CPU has bf16 units (AVX512-BF16 or AMX), else skipped with the reason; its
figure is inference only, so the goals compare inference columns.

Path error: validate.gates' figures over 4 seeded scene frames against onnxruntime fp32; each row's
verdict is its bundle's gate on that target (fixed before measuring: the target's [gate] for fp32
graphs, the int8 gates for int8 ones). Start: an OpenVINO runner built and its first frame stepped,
empty compiled-model cache, then 3 times warm (issue 22: <= 1 s warm). Each OpenVINO row also lists
at which precision its CPU plugin runs the compute nodes (the compiled model's runtime graph).
Results: benchmarks/results/openvino_target-<CPU kind>.txt.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from _bundle import bench_dir, default_bundle, progress
from _stamp import format_stamp, stamp
from rtvla_edge.core.errors import BundleError
from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.runtime.cpu import cpu_flags, cpu_int8_support
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.preprocess import Preprocessor
from rtvla_edge.runtime.session import SessionConfig
from rtvla_edge.runtime.targets import load_target
from rtvla_edge.validate.gates import driving_figures

# The goals of issue 22 per CPU kind (ms per driving frame, 2 threads, batch 1, inside the gate).
GOALS_MS = {"amx": 50.0, "vnni": 100.0}
# row -> (bundle suffix, precision, target it is gated on); "" is the fp32 bundle as exported.
ROW_BUNDLES = {
    "onnxruntime fp32": ("", "fp32", "cpu-shared"),
    "onnxruntime int8": ("-int8", "int8", "cpu-shared"),
    "OpenVINO f32": ("-ov-f32", "fp32", "openvino"),
    "OpenVINO bf16": ("-ov-bf16", "fp32", "openvino-bf16"),
    "OpenVINO int8 graph, f32": ("-int8-ov-f32", "int8", "openvino"),
    "OpenVINO int8 graph, bf16": ("-int8-ov-bf16", "int8", "openvino-bf16"),
}
TORCH_ROW = "torch.compile + bf16 autocast"

ACCURACY_FRAMES = 4
WARM_STARTS = 3
COMPUTE_NODES = ("Convolution", "FullyConnected", "MatMul", "Subgraph", "ScaledDotProductAttention", "MVN", "RMS",
                 "Softmax")


def runner_on(bundle, target_name: str, threads: int) -> DrivingRunner:
    target = load_target(target_name)
    return DrivingRunner(bundle, providers=target.providers, threads=threads, warmup=0,
                         session_config=SessionConfig(spin=target.spin, provider_options=target.provider_options))


def scenes(bundle) -> list[tuple]:
    camera = bundle.manifest["camera"]
    out = []
    for seed in range(ACCURACY_FRAMES):
        speed, targets = ego_state(seed)
        out.append((synthetic_frame(seed, width=camera["width"], height=camera["height"]), float(speed[0]), targets))
    return out


def outputs_of(runner, frames: list[tuple]) -> dict:
    plans = [runner.step(*frame, keep_visual_tokens=True) for frame in frames]
    return {name: np.stack([getattr(p, name) for p in plans]) for name in ("path", "speed_waypoints", "visual_tokens")}


def start_seconds(bundle, target_name: str, threads: int, frame: tuple) -> float:
    """Construct an OpenVINO runner and step its first frame: what a restart costs."""
    t0 = time.perf_counter()
    runner_on(bundle, target_name, threads).step(*frame)
    return time.perf_counter() - t0


def node_precisions(runner) -> str:
    """'FullyConnected 60 bf16, ...': compute nodes of the compiled runtime graph by runtime precision."""
    counts = Counter()
    for op in runner.session.compiled.get_runtime_model().get_ordered_ops():
        info = op.get_rt_info()
        kind = info["layerType"].astype(str)
        if kind in COMPUTE_NODES:
            counts[(kind, info["runtimePrecision"].astype(str))] += 1
    return ", ".join(f"{kind} {n} {precision}" for (kind, precision), n in sorted(counts.items()))


def gated_bundle(fp32, checkpoint: Path, suffix: str, precision: str, target: str):
    """<bench dir>/<fp32 name><suffix>: `fp32` at `precision` for `target` (quantize --target),
    made once; remade when it was derived from another fp32 bundle or no longer opens."""
    from rtvla_edge.quantize.bundle import quantize_bundle
    from rtvla_edge.quantize.derive import derived_from

    out = bench_dir() / f"{fp32.root.name}{suffix}"
    try:
        bundle = open_bundle(out)
        if bundle.manifest.get("derived_from", {}).get("manifest_sha256") == derived_from(fp32)["manifest_sha256"]:
            return bundle
    except BundleError:
        pass
    progress(f"derive {out.name}: {precision}, gated on {target}")
    quantize_bundle(fp32, out, precision=precision, checkpoint=checkpoint, target=target, trained_judge=False,
                    force=True, progress=progress)
    return open_bundle(out)


def torch_peer(checkpoint: Path, feed: dict, threads: int):
    """A row stepping torch.compile + bf16 autocast on the preprocessed frame (its `step` returns
    latency_ms and inference_ms, as a runner's plan does), or the reason it cannot be a peer here."""
    if not {"avx512_bf16", "amx_bf16"} & cpu_flags():
        return "this CPU has no bf16 units (AVX512-BF16, AMX): bf16 autocast would be emulated"
    try:
        import torch
    except ModuleNotFoundError:
        return "torch is not installed (pip install 'rtvla-edge[export]')"
    from rtvla_edge.models.checkpoint import load_checkpoint

    torch.set_num_threads(threads)
    compiled = torch.compile(load_checkpoint(checkpoint).model.eval())
    inputs = tuple(torch.from_numpy(feed[name]) for name in ("image", "speed", "target_points"))

    def step(*_frame) -> SimpleNamespace:
        t0 = time.perf_counter()
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            compiled(*inputs)
        ms = (time.perf_counter() - t0) * 1e3
        return SimpleNamespace(latency_ms=ms, inference_ms=ms)

    try:
        step()  # compiles
    except Exception as exc:  # inductor needs a C++ toolchain; a peer that cannot run is reported, not fatal
        return f"torch.compile failed: {type(exc).__name__}: {str(exc)[:300]}"
    return SimpleNamespace(step=step)


def build_rows(fp32, checkpoint: Path, threads: int) -> tuple[dict, dict]:
    """-> (runners by row name, bundles by row name)."""
    bundles = {"": fp32, "-int8": gated_bundle(fp32, checkpoint, "-int8", "int8", "cpu"),
               "-int8-ov-bf16": gated_bundle(fp32, checkpoint, "-int8-ov-bf16", "int8", "openvino-bf16"),
               "-int8-ov-f32": gated_bundle(fp32, checkpoint, "-int8-ov-f32", "int8", "openvino"),
               "-ov-f32": gated_bundle(fp32, checkpoint, "-ov-f32", "fp32", "openvino"),
               "-ov-bf16": gated_bundle(fp32, checkpoint, "-ov-bf16", "fp32", "openvino-bf16")}
    rows = {name: runner_on(bundles[suffix], target, threads) for name, (suffix, _, target) in ROW_BUNDLES.items()}
    return rows, {name: bundles[suffix] for name, (suffix, _, _) in ROW_BUNDLES.items()}


def verdict(bundle, target_name: str) -> str:
    """The gate this row's bundle passed on its target, from the bundle's own records."""
    if target_name == "cpu-shared":
        return "its bundle's own proof (fp32 parity; int8 gates)"
    (key, entry), = bundle.manifest["gated_on"].items()
    report = json.loads((bundle.root / entry["report"]).read_text())
    worst = min(report["checks"], key=lambda c: c["margin"])
    return (f"gated on {key}: {'PASS' if report['passed'] else 'FAIL'} (tightest {worst['graph']} {worst['metric']} "
            f"{worst['value']:.4g} vs {worst['limit']:g})")


def timed(rows: dict, frame: tuple, rounds: int, repeats: int) -> dict[str, dict[str, list[float]]]:
    samples = {name: {"latency": [], "inference": []} for name in rows}
    for _ in range(rounds):
        for name, runner in rows.items():
            runner.step(*frame)  # untimed: the row's pool wakes after the others ran
            for _ in range(repeats):
                plan = runner.step(*frame)
                samples[name]["latency"].append(plan.latency_ms)
                samples[name]["inference"].append(plan.inference_ms)
    return samples


def measure(args) -> dict:
    fp32 = open_bundle(args.bundle or default_bundle())
    checkpoint = Path(args.ckpt) if args.ckpt else bench_dir() / f"{fp32.root.name}.pt"
    frames = scenes(fp32)
    rows, bundles = build_rows(fp32, checkpoint, args.threads)
    contention = CpuContention().start()
    cold = start_seconds(bundles["OpenVINO f32"], "openvino", args.threads, frames[0])  # the cache starts empty
    warm = [start_seconds(bundles["OpenVINO f32"], "openvino", args.threads, frames[0]) for _ in range(WARM_STARTS)]
    start = {"cold_s": cold, "warm_s": warm, "machine_load": contention.stop()}
    reference = outputs_of(rows["onnxruntime fp32"], frames)
    accuracy = {}
    for name, runner in rows.items():
        figures = driving_figures(reference, outputs_of(runner, frames))
        accuracy[name] = {"path_max_m": figures["path_max_m"], "path_max_rel": figures["path_max_rel"],
                          "visual_cosine_min": figures["visual_cosine_min"],
                          "verdict": verdict(bundles[name], ROW_BUNDLES[name][2])}
    feed = {"image": Preprocessor(fp32.config["preprocess"])(frames[0][0]),
            "speed": np.array([[frames[0][1]]], np.float32), "target_points": np.asarray(frames[0][2], np.float32)[None]}
    peer = "--no-torch" if args.no_torch else torch_peer(checkpoint, feed, args.threads)
    timed_rows = {**rows, **({TORCH_ROW: peer} if not isinstance(peer, str) else {})}
    contention = CpuContention().start()
    samples = timed(timed_rows, frames[0], args.rounds, args.repeats)
    load = contention.stop()
    import openvino
    import torch  # the bundles were derived with it (the gates' reference)

    return {
        "stamp": stamp(threads=args.threads, providers=["CPUExecutionProvider", "OpenVINO CPU"],
                       precision="fp32/int8/bf16", machine_load=load, openvino=openvino.__version__,
                       torch=torch.__version__, cpu_int8=cpu_int8_support()),
        "p50_ms": {n: statistics.median(s["latency"]) for n, s in samples.items()},
        "inference_p50_ms": {n: statistics.median(s["inference"]) for n, s in samples.items()},
        "latency_ms": samples, "accuracy": accuracy, "openvino_start": start,
        "status": {n: r.status.to_json() for n, r in rows.items()},
        "node_precisions": {n: node_precisions(r) for n, r in rows.items() if r.status.backend == "openvino"},
        "bundles": {n: str(b.root) for n, b in bundles.items()},
        "torch_peer": peer if isinstance(peer, str) else None,
    }


def goals(record: dict) -> list[str]:
    """Issue 22's goals for this CPU kind, from the run's own medians (inference, gated rows)."""
    inference = record["inference_p50_ms"]
    path = record["stamp"]["cpu_int8"].get("int8_fast_path")
    fastest = min((n for n in inference if n != TORCH_ROW), key=inference.get)
    openvino_rows = [n for n in inference if n.startswith("OpenVINO")]
    best_openvino = min(openvino_rows, key=inference.get)
    lines = ["goals (issue 22; inference medians of this run, every row gated on its target):",
             f"  fastest gated row: {fastest}, {inference[fastest]:.1f} ms "
             f"({inference['onnxruntime fp32'] / inference[fastest]:.2f}x onnxruntime fp32)"]
    goal = GOALS_MS.get(path)
    lines.append(f"  goal for this CPU kind ({path}): " + (f"<= {goal:.0f} ms: {'met' if inference[fastest] <= goal else 'NOT met'}"
                                                      if goal else "the faster backend chosen by measurement: "
                                                      + ("onnxruntime" if fastest.startswith("onnxruntime") else "OpenVINO")))
    if TORCH_ROW in inference:
        lines.append(f"  vs {TORCH_ROW}: {inference[TORCH_ROW]:.1f} ms; fastest gated row "
                     f"{'ahead' if inference[fastest] < inference[TORCH_ROW] else 'BEHIND'} "
                     f"({inference[TORCH_ROW] / inference[fastest]:.2f}x)")
    else:
        lines.append(f"  {TORCH_ROW}: not timed ({record['torch_peer']})")
    as_exported = "OpenVINO bf16"
    lines.append(f"  vs OpenVINO on the graph as exported (fp32 graph, bf16 hint): {inference[as_exported]:.1f} ms; "
                 f"best OpenVINO row {best_openvino} {inference[best_openvino]:.1f} ms "
                 f"({inference[as_exported] / inference[best_openvino]:.2f}x)")
    return lines


def report(record: dict, args) -> str:
    s, start = record["stamp"], record["openvino_start"]
    load = s["machine_load"]
    lines = [format_stamp(s),
             f"openvino {s['openvino']}; CPU int8: {s['cpu_int8'].get('int8_fast_path')}; other processes' CPU share "
             f"{load['others_cpu_share']:.3f} (load average {load['load_average_start'][0]:.2f} -> "
             f"{load['load_average_end'][0]:.2f}); {args.rounds} rounds x {args.repeats} steps per row, medians; "
             f"path error: max over {ACCURACY_FRAMES} scene frames vs onnxruntime fp32",
             f"OpenVINO start to first frame (fp32 graph, f32): {start['cold_s']:.2f} s with an empty compiled-model "
             f"cache, then warm {', '.join(f'{s:.2f}' for s in start['warm_s'])} s (other processes' CPU share "
             f"{start['machine_load']['others_cpu_share']:.3f} meanwhile)"]
    base = record["inference_p50_ms"]["onnxruntime fp32"]
    for name, p50 in record["p50_ms"].items():
        inference = record["inference_p50_ms"][name]
        if name == TORCH_ROW:
            lines.append(f"  {name:<32} {'':>16} ({inference:6.1f} inference) {base / inference:5.2f}x  the same "
                         f"checkpoint on the same preprocessed frame, torch {record['stamp'].get('torch', '?')}")
            continue
        a = record["accuracy"][name]
        lines.append(f"  {name:<32} {p50:7.1f} ms/frame ({inference:6.1f} inference) {base / inference:5.2f}x  path error "
                     f"max {a['path_max_m']:.4f} m ({a['path_max_rel']:.2%} of extent), visual cosine min "
                     f"{a['visual_cosine_min']:.5f}; {a['verdict']}; ran on {_ran_on(record['status'][name])}")
    lines.append("compute nodes by runtime precision:")
    lines += [f"  {name}: {text}" for name, text in record["node_precisions"].items()]
    lines += goals(record)
    return "\n".join(lines)


def _ran_on(status: dict) -> str:
    return " ".join(filter(None, (status["backend"], status["device"], status["precision"])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", help="fp32 bundle (default: the cached rtvla-small bundle)")
    parser.add_argument("--ckpt", help="its checkpoint, the gates' reference (default: <bench dir>/<name>.pt)")
    parser.add_argument("--no-torch", action="store_true", help=f"skip the {TORCH_ROW} peer row")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3, help="timed steps per row per round")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    try:
        import openvino  # noqa: F401
    except ModuleNotFoundError:
        raise SystemExit("openvino is not installed (pip install 'rtvla-edge[openvino]'): nothing to measure") from None
    # A fresh compiled-model cache for this run, so the cold start is cold; the targets expand it at load.
    with tempfile.TemporaryDirectory(prefix="openvino-bench-") as cache:
        os.environ["RTVLA_EDGE_CACHE"] = cache
        record = measure(args)
    text = report(record, args)
    kind = record["stamp"]["cpu_int8"].get("int8_fast_path")
    (Path(__file__).parent / "results" / f"openvino_target-{kind}.txt").write_text(text + "\n")
    print(json.dumps(record, indent=2) if args.json else text)


if __name__ == "__main__":
    main()
