"""Fleet jobs on this machine: explain throughput local vs Ray, Ray's per-frame cost, cached teacher targets.

    flock /work/coord/heavy.lock python benchmarks/fleet.py [--profile rtvla-small] [--frames 24]
        [--student rtvla-tiny --teacher simlingo-tiny --samples 8 --steps 6] [--json]

Explain: two recorder dumps of `--frames` frames in all, made with the `--profile` bundle (exported
once into $RTVLA_BENCH_DIR), explained with `--max-tokens` tokens per frame by:

    local 1x1, local 1x2     the local engine, one worker with 1 and with 2 intra-op threads
    ray 1x2, ray 2x1         Ray Data, 1 actor x 2 threads and 2 actors x 1 thread (one ray.init,
                             2 CPUs, started before and timed apart)

Each configuration explains the first log alone and then both logs (fresh results files): the
wall-time difference over the frame difference is the marginal cost of a frame, every start-up
(actors, sessions) cancelled; start-up is what is left of the smaller run. Ray's per-frame overhead
is the marginal ms/frame of ray 1x2 minus local 1x2: the same worker with the same threads.

Distillation (stage 1, the driving stage): `--samples` synthetic samples for the --student /
--teacher pair, the teacher's targets made once (timed), then `--steps` steps with the live teacher
and `--steps` with the cached targets, same seed and batches: median step time after the first,
and the two first-step losses. Finally the figures a cluster plan needs, from what was measured:
per-worker memory (RSS growth when a worker opens the bundle) and the driver's row-append rate.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import psutil
import torch

from _bundle import default_bundle, progress
from _stamp import format_stamp, stamp
from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.fleet import EngineOptions, ResultsFile, explain_logs
from rtvla_edge.fleet.explainer import ROW_FORMAT, FrameExplainer
from rtvla_edge.fleet.logs import bundle_manifest_sha256
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.runtime.carla_agent import as_recorded
from rtvla_edge.runtime.cpu import feature_summary
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.recorder import Recorder

RUNS = {"local 1x1": ("local", 1, 1), "local 1x2": ("local", 1, 2), "ray 1x2": ("ray", 1, 2), "ray 2x1": ("ray", 2, 1)}


def make_logs(bundle: Path, root: Path, frames: int) -> list[Path]:
    runner = DrivingRunner(bundle, warmup=0)
    logs = []
    for n, count in enumerate((frames // 2, frames - frames // 2)):
        recorder = Recorder(max_frames=count)
        for i in range(count):
            frame = synthetic_frame(100 * n + i)
            speed, target_points = ego_state(100 * n + i)
            plan = runner.step(as_recorded(frame), float(speed[0]), target_points)
            recorder.record(frame, frame_id=i, timestamp=i / 20, speed=float(speed[0]), target_points=target_points,
                            plan={"path": plan.path})
        logs.append(recorder.dump(root / f"log{n}"))
    return logs


def explain_runs(bundle: Path, logs: list[Path], root: Path, max_tokens: int, batch: int) -> dict:
    """Each configuration explains the first log alone, then both: the difference in wall time over
    the difference in frames is the marginal cost of a frame, with every start-up cost cancelled."""
    import ray

    start = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    results = {"ray_init_s": round(time.perf_counter() - start, 2)}
    for name, (engine, workers, threads) in RUNS.items():
        options = EngineOptions(engine=engine, workers=workers, threads=threads, batch_size=batch)
        runs = [explain_logs(chosen, bundle, root / f"{name.replace(' ', '-')}-{len(chosen)}.jsonl",
                             max_new_tokens=max_tokens, engine=options) for chosen in (logs[:1], logs)]
        small, large = runs
        marginal_s = (large.seconds - small.seconds) / (large.done - small.done)
        results[name] = {"wall_s": round(large.seconds, 2), "frames": large.done, "failed": large.failed,
                         "frames_per_s_wall": round(large.frames_per_s, 3),
                         "ms_per_frame_marginal": round(marginal_s * 1e3, 1),
                         "frames_per_s_marginal": round(1 / marginal_s, 3),
                         "startup_s": round(small.seconds - small.done * marginal_s, 2)}
        progress(f"{name}: {results[name]}")
    ray.shutdown()
    results["ray_overhead_ms_per_frame"] = round(results["ray 1x2"]["ms_per_frame_marginal"]
                                                 - results["local 1x2"]["ms_per_frame_marginal"], 1)
    return results


def worker_memory_mb(bundle: Path) -> dict:
    process = psutil.Process()
    before = process.memory_info().rss
    worker = FrameExplainer(bundle=str(bundle), bundle_sha256=bundle_manifest_sha256(bundle), threads=1)
    rss = (process.memory_info().rss - before) / 2 ** 20
    del worker
    files = sum(p.stat().st_size for p in bundle.iterdir() if p.is_file()) / 2 ** 20
    return {"worker_rss_growth_mb": round(rss, 1), "bundle_files_mb": round(files, 1)}


def append_rate(root: Path, rows: int = 2000, per_batch: int = 4) -> float:
    """Rows/s the driver appends (one write + fsync per batch), with rows the size of real ones."""
    row = {"format": ROW_FORMAT, "status": "ok", "tokens": list(range(40)), "text": "x" * 200,
           "path": [[0.123456789, 1.23456789]] * 20, "speed_waypoints": [[0.1, 0.2]] * 10}
    start = time.perf_counter()
    with ResultsFile(root / "append.jsonl") as out:
        for b in range(0, rows, per_batch):
            out.append([{**row, "key": f"k{b + i}"} for i in range(per_batch)])
    return rows / (time.perf_counter() - start)


def distill_runs(root: Path, student: str, teacher: str, samples: int, steps: int, batch: int) -> dict:
    from click.testing import CliRunner

    from rtvla_edge.cli import main
    from rtvla_edge.distill.schedule import TrainOptions
    from rtvla_edge.distill.trainer import distill_files
    from rtvla_edge.fleet.teacher_targets import teacher_targets
    from rtvla_edge.models.checkpoint import init_checkpoint

    result = CliRunner().invoke(main, ["distill-data", "--synthetic", str(samples), "-o", str(root / "data"),
                                       "--student-profile", student, "--teacher-profile", teacher])
    assert result.exit_code == 0, result.output
    init_checkpoint(teacher, root / "teacher.pt", seed=1)
    threads = torch.get_num_threads()
    made = teacher_targets(root / "teacher.pt", root / "data", root / "targets", student,
                           engine=EngineOptions(threads=threads, batch_size=batch))
    runs = {}
    for name, targets in (("live teacher", None), ("cached targets", root / "targets")):
        history = distill_files(root / "teacher.pt", student, root / "data", root / f"{name[:4]}.pt", "1",
                                TrainOptions(steps=steps, batch=batch, checkpoint_every=10 ** 6),
                                teacher_targets=targets).history
        runs[name] = {"step_s_median": round(statistics.median(r.seconds for r in history[1:]), 4),
                      "first_step_loss": history[0].loss, "first_step_terms": history[0].terms}
        progress(f"stage 1, {name}: {runs[name]}")
    runs["speedup_cached_over_live"] = round(runs["live teacher"]["step_s_median"]
                                             / runs["cached targets"]["step_s_median"], 2)
    runs["targets_s"] = round(made.seconds, 2)
    runs["targets_s_per_sample"] = round(made.seconds / samples, 4)
    runs["first_step_losses_equal"] = runs["live teacher"]["first_step_loss"] == runs["cached targets"]["first_step_loss"]
    return {"student": student, "teacher": teacher, "samples": samples, "steps": steps, "batch": batch,
            "torch_threads": threads, **runs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="rtvla-small", help="bundle profile for explain (default rtvla-small)")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--max-tokens", type=int, default=8)
    parser.add_argument("--batch", type=int, default=2, help="frames per worker call")
    parser.add_argument("--student", default="rtvla-tiny")
    parser.add_argument("--teacher", default="simlingo-tiny")
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--distill-batch", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    contention = CpuContention().start()
    bundle = default_bundle(args.profile)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        logs = make_logs(bundle, root, args.frames)
        explain = explain_runs(bundle, logs, root, args.max_tokens, args.batch)
        memory = worker_memory_mb(bundle)
        rate = append_rate(root)
        torch.set_num_threads(psutil.cpu_count(logical=False) or 1)
        (root / "distill").mkdir()
        distill = distill_runs(root / "distill", args.student, args.teacher, args.samples, args.steps,
                               batch=args.distill_batch)
    import ray

    record = {"stamp": stamp(threads=None, providers=["CPUExecutionProvider"], cpu_flags=feature_summary(),
                             ray=ray.__version__, torch=torch.__version__, profile=args.profile,
                             machine_load=contention.stop()),
              "explain": explain, "memory": memory, "driver_append_rows_per_s": round(rate), "distill": distill}
    if args.json:
        print(json.dumps(record, indent=2))
        return
    print(format_stamp(record["stamp"]))
    print(f"cpu flags: {record['stamp']['cpu_flags']}; ray {ray.__version__}, torch {torch.__version__}; other "
          f"processes' share of the CPU during the run: {record['stamp']['machine_load']['others_cpu_share']:.0%}")
    print(f"\nexplain, {args.profile} bundle, {args.frames} frames, {args.max_tokens} tokens each "
          f"(ray.init {explain['ray_init_s']} s, not counted):")
    base = explain["local 1x2"]["frames_per_s_marginal"]
    for name in RUNS:
        r = explain[name]
        print(f"  {name:<10} wall {r['wall_s']:6.1f} s ({r['frames_per_s_wall']:5.2f} frames/s, start-up "
              f"{r['startup_s']:4.1f} s); marginal {r['ms_per_frame_marginal']:6.1f} ms/frame = "
              f"{r['frames_per_s_marginal']:5.2f} frames/s, {r['frames_per_s_marginal'] / base:.2f}x local 1x2")
    print(f"  Ray's per-frame overhead (ray 1x2 - local 1x2, marginal): {explain['ray_overhead_ms_per_frame']} ms")
    print(f"  per worker: {memory['worker_rss_growth_mb']} MB RSS for a bundle of {memory['bundle_files_mb']} MB; "
          f"the driver appends {record['driver_append_rows_per_s']} rows/s")
    per_core = explain["local 1x1"]["frames_per_s_marginal"]
    print(f"  expected on N machines of C cores, 1-thread workers: about N x C x {per_core:.2f} frames/s (frames are "
          f"independent, each worker holds its own sessions), until the driver's {record['driver_append_rows_per_s']} "
          f"rows/s or the shared storage feeding every frame's JPEG to the workers is the limit; memory per "
          f"node C x {memory['worker_rss_growth_mb']:.0f} MB")
    d = distill
    print(f"\ndistillation stage 1, {d['student']} from {d['teacher']}, batch {d['batch']}, {d['steps']} steps, "
          f"{d['torch_threads']} torch threads (median step after the first):")
    print(f"  live teacher    {d['live teacher']['step_s_median'] * 1e3:8.1f} ms/step  first loss "
          f"{d['live teacher']['first_step_loss']!r}")
    print(f"  cached targets  {d['cached targets']['step_s_median'] * 1e3:8.1f} ms/step  first loss "
          f"{d['cached targets']['first_step_loss']!r}")
    print(f"  {d['speedup_cached_over_live']}x faster per step; first-step losses "
          f"{'bit-identical' if d['first_step_losses_equal'] else 'differ'}; targets took {d['targets_s']} s "
          f"({d['targets_s_per_sample'] * 1e3:.0f} ms/sample, once)")


if __name__ == "__main__":
    sys.exit(main())
