"""The OpenVINO backend beside onnxruntime on the driving frame, through the runtime's own runner.

    pip install 'rtvla-edge[openvino]'
    python benchmarks/openvino_backend.py [--bundle DIR] [--int8 DIR] [--threads 2] [--rounds 5] [--json]

Rows, one DrivingRunner each (what a car runs: checks, preprocessing, inference), stepped in
interleaved rounds in one run (one untimed step per row per round, then --repeats timed ones):

    onnxruntime fp32 / int8          target cpu-shared: sleeping workers, so no onnxruntime pool
                                     spins through the OpenVINO rows that follow it in a round
    OpenVINO f32 / bf16              targets openvino / openvino-bf16 (their TOML holds the options)
    OpenVINO int8 graph, f32 / bf16  the targets' options on the int8 bundle's QDQ driving graph,
                                     through the backend's session (UngatedGraph: the runtime refuses it)

int8 rows need an int8 bundle (--int8, else <bench dir>/<name>-int8, as `rtvla-edge quantize`
or benchmarks/precision.py make it); without one they are skipped and the output says so.

Path error: validate.gates' figures over 4 seeded scene frames against onnxruntime fp32, judged
against the target's [gate] (bounds fixed in the TOML before measuring); the int8 graph has no
OpenVINO gate, so its rows are reported, not judged. Start: an OpenVINO runner constructed and its
first frame stepped, with an empty compiled-model cache, then 3 times with the cache warm (issue 22
asks <= 1 s warm; `import openvino` is done before, as in a running vehicle process). Each OpenVINO row also lists at which precision its CPU plugin runs the
compute nodes (the compiled model's runtime graph), which is where bf16 and int8 differ.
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

from _bundle import bench_dir, default_bundle
from _stamp import format_stamp, stamp
from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.runtime.cpu import cpu_int8_support
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.openvino_backend import open_openvino
from rtvla_edge.runtime.preprocess import Preprocessor
from rtvla_edge.runtime.session import SessionConfig, SessionStatus
from rtvla_edge.runtime.targets import load_target
from rtvla_edge.validate.gates import driving_figures, judge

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


class UngatedGraph:
    """A bundle's driving graph on OpenVINO through the backend's own session, for measurement only:
    the runtime refuses a reduced graph there (session.openvino_refusal: no OpenVINO gate covers it),
    so this row compiles it itself and feeds it as DrivingRunner does (same Preprocessor; `run` copies
    the outputs out where the runner's binding does not, well under a millisecond here)."""

    def __init__(self, bundle, target_name: str, threads: int):
        graph = bundle.graphs["driving"]
        self.session = open_openvino(bundle.path("driving"), bundle.manifest["files"][graph.file],
                                     load_target(target_name).provider_options["openvino"], threads, True)
        self.status = SessionStatus(("OpenVINO",), ("OpenVINO",), graph="driving", backend="openvino",
                                    device=self.session.device, precision=self.session.precision)
        self.preprocessor = Preprocessor(bundle.config["preprocess"])

    def step(self, frame, speed: float, target_points, keep_visual_tokens: bool = False) -> SimpleNamespace:
        t0 = time.perf_counter()
        feed = {"image": self.preprocessor(frame), "speed": np.array([[speed]], np.float32),
                "target_points": np.asarray(target_points, np.float32)[None]}
        t1 = time.perf_counter()
        path, speed_waypoints, visual = self.session.run(["path", "speed_waypoints", "visual_tokens"], feed)
        t2 = time.perf_counter()
        return SimpleNamespace(path=path[0], speed_waypoints=speed_waypoints[0], visual_tokens=visual[0],
                               latency_ms=(t2 - t0) * 1e3, inference_ms=(t2 - t1) * 1e3)


def build_rows(fp32, int8, threads: int) -> tuple[dict, dict, list[str]]:
    """-> (runners by row name, target by row name, notes)."""
    rows = {"onnxruntime fp32": runner_on(fp32, "cpu-shared", threads)}
    targets = {"onnxruntime fp32": "cpu-shared"}
    if int8 is not None:
        rows["onnxruntime int8"], targets["onnxruntime int8"] = runner_on(int8, "cpu-shared", threads), "cpu-shared"
    for target, hint in (("openvino", "f32"), ("openvino-bf16", "bf16")):
        rows[f"OpenVINO {hint}"], targets[f"OpenVINO {hint}"] = runner_on(fp32, target, threads), target
    for target, hint in (("openvino", "f32"), ("openvino-bf16", "bf16")) if int8 is not None else ():
        name = f"OpenVINO int8 graph, {hint} (ungated)"
        rows[name], targets[name] = UngatedGraph(int8, target, threads), target
    notes = [] if int8 is not None else ["no int8 bundle: the int8 rows are skipped (--int8 DIR, or rtvla-edge quantize)"]
    return rows, targets, notes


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
    int8_dir = Path(args.int8) if args.int8 else bench_dir() / f"{fp32.root.name}-int8"
    int8 = open_bundle(int8_dir) if int8_dir.is_dir() else None
    frames = scenes(fp32)
    contention = CpuContention().start()
    cold = start_seconds(fp32, "openvino", args.threads, frames[0])  # the cache starts empty
    warm = [start_seconds(fp32, "openvino", args.threads, frames[0]) for _ in range(WARM_STARTS)]
    start = {"cold_s": cold, "warm_s": warm, "machine_load": contention.stop()}
    rows, targets, notes = build_rows(fp32, int8, args.threads)
    reference = outputs_of(rows["onnxruntime fp32"], frames)
    accuracy = {}
    for name, runner in rows.items():
        figures = driving_figures(reference, outputs_of(runner, frames))
        gate = load_target(targets[name]).gate if "OpenVINO" in name and "int8" not in name else {}
        report = judge(targets[name], ACCURACY_FRAMES, {"driving": figures}, gate)
        accuracy[name] = {"path_max_m": figures["path_max_m"], "path_max_rel": figures["path_max_rel"],
                          "visual_cosine_min": figures["visual_cosine_min"],
                          "gate": None if not gate else not report.failures(), "failures": report.failures()}
    contention = CpuContention().start()
    samples = timed(rows, frames[0], args.rounds, args.repeats)
    load = contention.stop()
    import openvino

    return {
        "stamp": stamp(threads=args.threads, providers=["CPUExecutionProvider", "OpenVINO CPU"],
                       precision="fp32/int8/bf16", machine_load=load, openvino=openvino.__version__,
                       cpu_int8=cpu_int8_support()),
        "p50_ms": {n: statistics.median(s["latency"]) for n, s in samples.items()},
        "inference_p50_ms": {n: statistics.median(s["inference"]) for n, s in samples.items()},
        "latency_ms": samples, "accuracy": accuracy, "openvino_start": start,
        "status": {n: r.status.to_json() for n, r in rows.items()},
        "node_precisions": {n: node_precisions(r) for n, r in rows.items() if r.status.backend == "openvino"},
        "bundles": {"fp32": str(fp32.root), "int8": str(int8.root) if int8 else None}, "notes": notes,
    }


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
    base = record["p50_ms"]["onnxruntime fp32"]
    for name, p50 in record["p50_ms"].items():
        a = record["accuracy"][name]
        verdict = {None: "not gated", True: "gate PASS", False: f"gate FAIL {a['failures']}"}[a["gate"]]
        lines.append(f"  {name:<36} {p50:7.1f} ms/frame ({record['inference_p50_ms'][name]:6.1f} inference) "
                     f"{base / p50:5.2f}x  path error max {a['path_max_m']:.4f} m ({a['path_max_rel']:.2%} of extent), "
                     f"visual cosine min {a['visual_cosine_min']:.5f}, {verdict}; ran on {_ran_on(record['status'][name])}")
    lines.append("compute nodes by runtime precision:")
    lines += [f"  {name}: {text}" for name, text in record["node_precisions"].items()]
    lines += [f"note: {note}" for note in record["notes"]]
    return "\n".join(lines)


def _ran_on(status: dict) -> str:
    return " ".join(filter(None, (status["backend"], status["device"], status["precision"])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", help="fp32 bundle (default: the cached rtvla-small bundle)")
    parser.add_argument("--int8", help="int8 bundle (default: <bench dir>/<name>-int8 when it exists)")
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
    print(json.dumps(record, indent=2) if args.json else report(record, args))


if __name__ == "__main__":
    main()
