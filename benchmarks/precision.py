"""The precision table: fp32, int8 and int4 bundles of one checkpoint, timed side by side, with
their gates' figures, their memory and size, the decode floors, and onnxruntime-genai int4 as a peer.

    flock /work/coord/heavy.lock python benchmarks/precision.py [--bundle DIR --ckpt CKPT]
        [--threads 2] [--repeats 5] [--no-genai] [--json]

1. Bundles: int8 and int4 are derived from the fp32 bundle by `quantize_bundle` (the gated path a
   user runs, the SmolLM2 judge included), once, next to the fp32 bundle; their gate reports are
   the accuracy figures (the fp32 checkpoint as reference; rtvla-small is a random init, so the
   driving errors measure what quantization changes, not driving quality).
2. Speed, interleaved round by round across precisions (and genai): the driving graph alone per
   frame; the decoder as deployed (prefill of the latents + the commentary prompt, then ms/token);
   and the speed goal's shape: a 96-id prompt + 64 greedy tokens through the runtime's KVDecoder.
3. Floors per precision: the decoder's weight bytes over the read rate of the kernel that reads
   them (`_floor.GemvProbe`) on exactly that many bytes (the same cache behaviour as a decode
   step), probed before and after the timing; beside it the rate on 2x the last-level cache.
4. Resident memory: a fresh process per bundle opens its runners, drives a frame and 4 tokens,
   and reports VmRSS / VmHWM.
5. Where the CPU has AMX-BF16: the torch.compile + bf16 peer of the driving graph
   (benchmarks/driving_int8.py's), after the onnxruntime runs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _bundle import bench_dir, default_bundle, progress
from _floor import GemvProbe, decoder_weight_bytes, kind_of
from _stamp import format_stamp, stamp
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.session import SessionConfig

PRECISIONS = ("fp32", "int8", "int4")
PROMPT, NEW_TOKENS = 96, 64  # the speed goal's generation: prompt + 64 greedy tokens


def derived_bundles(fp32: Path, checkpoint: Path, rebuild: bool) -> tuple[dict[str, Path], dict[str, str]]:
    """The int8 and int4 bundles through the gated path; a precision whose gate fails is still timed,
    from an ungated copy of the same graphs, and its row says the gate failed and why."""
    from rtvla_edge.core.errors import ParityError
    from rtvla_edge.quantize.bundle import quantize_bundle

    bundles, failed = {"fp32": fp32}, {}
    for precision in PRECISIONS[1:]:
        out = fp32.parent / f"{fp32.name}-{precision}"
        if rebuild or not (out / "manifest.json").is_file():
            progress(f"derive {out} ({precision})")
            try:
                quantize_bundle(fp32, out, precision=precision, checkpoint=checkpoint, force=True, progress=progress)
            except ParityError as exc:
                failed[precision] = str(exc)
                progress(f"{precision}: {exc}; timing an ungated copy of its graphs")
                ungated_copy(fp32, out, precision, exc.report, checkpoint)
        bundles[precision] = out
    return bundles, failed


def ungated_copy(fp32_dir: Path, out: Path, precision: str, report, checkpoint: Path) -> None:
    """The precision's graphs and a manifest, for timing only; gates.json holds the failed report."""
    import shutil

    from rtvla_edge.models.checkpoint import load_checkpoint
    from rtvla_edge.quantize.calibration import Calibration
    from rtvla_edge.quantize.convert import DecoderSource, convert_graph
    from rtvla_edge.quantize.derive import write_derived
    from rtvla_edge.quantize.precision import GRAPH_PRECISION
    from rtvla_edge.validate.tolerances import limits_for, reference_profile

    fp32 = open_bundle(fp32_dir)
    loaded = load_checkpoint(checkpoint)
    profile = reference_profile(loaded, None)
    decoder = DecoderSource.of(loaded.model.decoder, fp32)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    (out / "gates.json").write_text(json.dumps(report.to_json(), indent=2))
    calibration = Calibration(fp32.manifest, None, 32)

    def make_graph(graph: str, graph_precision: str, destination: Path) -> dict:
        # the gate's own limits, as the derivation used: the graphs that failed it, not others
        return convert_graph(graph, graph_precision, fp32.path(graph), destination, calibration,
                             limits_for(profile, graph_precision), decoder=decoder)

    write_derived(fp32, out, GRAPH_PRECISION[precision], make_graph, calibration, precision=precision,
                  parity={"passed": False, "kind": "ungated copy for timing"})


class Decoding:
    """One bundle's language branch: the deployed prefill + per-token, and the 96 + 64 generation."""

    def __init__(self, bundle, threads: int):
        self.runner = LanguageRunner(bundle, SessionConfig(threads=threads))  # as deployed: spinning decoder
        self.visual = np.random.default_rng(0).standard_normal((1, *self.runner.visual_shape)).astype(np.float32)
        self.prompt = np.random.default_rng(1).integers(0, 151655, (1, PROMPT), dtype=np.int64)

    def deployed(self) -> dict:
        c = self.runner.generate(self.visual, 33, stop_ids=())
        return {"prefill_ms": c.prefill_ms, "token_ms": statistics.median(c.token_ms)}

    def goal(self) -> dict:
        kv = self.runner.kv
        kv.reserve(1, PROMPT + NEW_TOKENS)
        t0 = time.perf_counter()
        outputs, cache = kv.step(self.prompt, kv.no_embeds(1), kv.empty_cache(1))
        t1 = time.perf_counter()
        steps = []
        for _ in range(NEW_TOKENS - 1):  # the prefill produced token 1
            s0 = time.perf_counter()
            ids = outputs["logits"].argmax(-1)[:, None]
            outputs, cache = kv.step(ids, kv.no_embeds(1), cache)
            steps.append(time.perf_counter() - s0)
        return {"prefill96_ms": (t1 - t0) * 1e3, "token64_ms": float(np.median(steps)) * 1e3,
                "total_ms": (time.perf_counter() - t0) * 1e3}


def time_all(bundles: dict, threads: int, repeats: int, genai) -> dict:
    drivers = {p: DrivingRunner(b.root, threads=threads, warmup=1, session_config=SessionConfig(spin=False))
               for p, b in bundles.items()}
    decoders = {p: Decoding(b, threads) for p, b in bundles.items()}
    frame = np.random.default_rng(2).integers(0, 256, (bundles["fp32"].manifest["camera"]["height"],
                                                      bundles["fp32"].manifest["camera"]["width"], 3), dtype=np.uint8)
    samples = {p: {"frame_ms": [], "graph_ms": [], "prefill_ms": [], "token_ms": [], "prefill96_ms": [],
                   "token64_ms": [], "total_ms": []} for p in bundles}
    if genai is not None:
        samples["genai-int4"] = {"prefill96_ms": [], "token64_ms": [], "total_ms": []}
    for round_ in range(repeats + 1):  # round 0 is warm-up
        for p in bundles:
            for _ in range(5):
                plan = drivers[p].step(frame, 5.0, np.array([[10.0, 0.0], [30.0, 0.0]], np.float32))
                if round_:
                    samples[p]["frame_ms"].append(plan.latency_ms)
                    samples[p]["graph_ms"].append(plan.inference_ms)
            deployed, goal = decoders[p].deployed(), decoders[p].goal()
            if round_:
                for k, v in {**deployed, **goal}.items():
                    samples[p][k].append(v)
        if genai is not None:
            run = genai()
            if round_:
                for k in ("prefill96_ms", "token64_ms", "total_ms"):
                    samples["genai-int4"][k].append(run[k])
    return {p: {k: float(np.median(v)) for k, v in s.items() if v} for p, s in samples.items()}


RSS_SCRIPT = """
import sys, numpy as np
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.session import SessionConfig
d = DrivingRunner(sys.argv[1], threads=int(sys.argv[2]), warmup=1)
m = d.bundle.manifest["camera"]
plan = d.step(np.zeros((m["height"], m["width"], 3), np.uint8), 5.0, np.array([[10., 0.], [30., 0.]], np.float32),
              keep_visual_tokens=True)
LanguageRunner(d.bundle, SessionConfig(threads=int(sys.argv[2]))).generate(plan.visual_tokens[None], 4, stop_ids=())
status = dict(line.split(":", 1) for line in open("/proc/self/status") if ":" in line)
print(int(status["VmRSS"].split()[0]) * 1024, int(status["VmHWM"].split()[0]) * 1024)
"""


def resident(bundle: Path, threads: int) -> dict:
    out = subprocess.run([sys.executable, "-c", RSS_SCRIPT, str(bundle), str(threads)], check=True,
                         capture_output=True, text=True).stdout.split()
    return {"rss_mb": int(out[0]) / 1e6, "peak_rss_mb": int(out[1]) / 1e6}


def gate_figures(bundle: Path) -> dict:
    path = bundle / "gates.json"
    return json.loads(path.read_text())["figures"] if path.is_file() else {}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="fp32 bundle (default: the cached rtvla-small bundle)")
    parser.add_argument("--ckpt", help="its checkpoint (default: the cached rtvla-small.pt)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rebuild", action="store_true", help="re-derive the int8 and int4 bundles")
    parser.add_argument("--no-genai", action="store_true", help="skip the onnxruntime-genai int4 peer")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    fp32 = Path(args.bundle or default_bundle())
    checkpoint = Path(args.ckpt or bench_dir() / "rtvla-small.pt")
    paths, failed = derived_bundles(fp32, checkpoint, args.rebuild)
    bundles = {p: open_bundle(path) for p, path in paths.items()}

    genai_reason, genai, genai_dims = None, None, None
    if args.no_genai:
        genai_reason = "skipped: --no-genai"
    else:
        import _genai_peer

        genai_reason = _genai_peer.unavailable_reason()
        if genai_reason is None:
            t = bundles["fp32"].config["decoder"]["transformer"]
            genai_dims = {**t, "vocab": bundles["fp32"].config["decoder"]["vocab_size"]}
            model_dir = _genai_peer.build(t, genai_dims["vocab"], fp32.parent / "genai-peer", progress)
            prompt = np.random.default_rng(1).integers(0, 151655, PROMPT)
            genai = _genai_peer.GenaiPeer(model_dir, prompt, NEW_TOKENS, args.threads).run

    contention = CpuContention().start()
    # Per precision, two probes of its kernel: the decoder's own weight bytes (the floor: the same
    # read, the same cache) and 2x the last-level cache (the DRAM-streaming rate, for comparison).
    sizes = {p: decoder_weight_bytes(b.path("decoder")) for p, b in bundles.items()}
    probes = {p: GemvProbe(kind_of(b.manifest), args.threads, nbytes=sizes[p]) for p, b in bundles.items()}
    dram = {kind: GemvProbe(kind, args.threads) for kind in ("fp32", "int8", "int4")}
    for probe in [*probes.values(), *dram.values()]:
        probe.probe()
    timings = time_all(bundles, args.threads, args.repeats, genai)
    for probe in [*probes.values(), *dram.values()]:
        probe.probe()
    load = contention.stop()
    rows = {}
    for p, bundle in bundles.items():
        kind = kind_of(bundle.manifest)
        weights = sizes[p]
        floor_ms = weights / probes[p].best * 1e3
        rows[p] = {**timings[p], **resident(paths[p], args.threads),
                   "bundle_mb": sum(f.stat().st_size for f in paths[p].iterdir() if f.is_file()) / 1e6,
                   "decoder_weight_mb": weights / 1e6, "gemv_gb_s": probes[p].best / 1e9, "floor_ms": floor_ms,
                   "dram_gemv_gb_s": dram[kind].best / 1e9, "dram_floor_ms": weights / dram[kind].best * 1e3,
                   "token_over_floor": timings[p]["token_ms"] / floor_ms, "gates": gate_figures(paths[p]),
                   "gate_failed": failed.get(p),
                   "graph_precisions": {g: bundle.manifest["graphs"][g].get("precision", "fp32") for g in bundle.graphs}}
    peer = None
    if genai is not None:
        peer = {**timings["genai-int4"], "dims": genai_dims}
    bf16 = bf16_peer(checkpoint, bundles["fp32"], args.threads)
    from rtvla_edge.runtime.cpu import cpu_int8_support

    record = {"stamp": stamp(threads=args.threads, providers=["CPUExecutionProvider"], precision="fp32/int8/int4",
                             repeats=args.repeats, machine_load=load, bundle=str(fp32)),
              "cpu_int8": cpu_int8_support(), "rows": rows, "genai_int4": peer, "genai_reason": genai_reason,
              "torch_bf16": bf16}
    print(json.dumps(record, indent=2) if args.json else render(record))


def bf16_peer(checkpoint: Path, bundle, threads: int) -> dict:
    from driving_int8 import torch_bf16_peer
    from rtvla_edge.runtime.cpu import cpu_int8_support
    from rtvla_edge.validate.parity_runs import driving_feed

    feed = driving_feed(bundle, 1, None)
    return torch_bf16_peer(checkpoint, feed, threads, 20, cpu_int8_support())


def render(r: dict) -> str:
    rows, fp32 = r["rows"], r["rows"]["fp32"]
    out = [format_stamp(r["stamp"]), f"CPU int8: {r['cpu_int8'].get('int8_fast_path')} ({r['cpu_int8'].get('note', '')})",
           "", f"{'':<22}" + "".join(f"{p:>16}" for p in rows) + f"{'genai int4':>16}"]
    g = r["genai_int4"] or {}

    def line(label, key, fmt="{:.2f}", ratio=False, peer=None):
        cells = []
        for p, row in rows.items():
            v = row.get(key)
            text = "-" if v is None else fmt.format(v)
            if ratio and v:
                text += f" ({fp32[key] / v:.2f}x)"
            cells.append(f"{text:>16}")
        pv = g.get(peer or key) if g else None
        cells.append(f"{'-' if pv is None else fmt.format(pv):>16}")
        out.append(f"{label:<22}" + "".join(cells))

    line("driving graph ms", "graph_ms", ratio=True)
    line("driving step ms", "frame_ms", ratio=True)
    line("prefill ms (deployed)", "prefill_ms", ratio=True)
    line("ms/token (deployed)", "token_ms", ratio=True)
    line("decoder weights MB", "decoder_weight_mb", "{:.1f}")
    line("kernel read GB/s", "gemv_gb_s", "{:.1f}")
    line("floor ms/token", "floor_ms")
    line("DRAM-rate floor ms", "dram_floor_ms")
    line("token / floor", "token_over_floor")
    line("prompt96 prefill ms", "prefill96_ms", ratio=True)
    line("ms/token (96+64)", "token64_ms", ratio=True)
    line("96 + 64 total ms", "total_ms", ratio=True)
    line("resident MB", "rss_mb", "{:.0f}")
    line("bundle MB", "bundle_mb", "{:.1f}")
    imported, off_grid = "SmolLM2-135M as imported", "SmolLM2-135M off its Q4_1 grid"
    for label, path in (("path max m", ("driving", "path_max_m")), ("path max rel", ("driving", "path_max_rel")),
                        ("path p99 m", ("driving", "path_p99_m")), ("speed wp max m", ("driving", "speed_max_m")),
                        ("visual cosine min", ("driving", "visual_cosine_min")),
                        ("random dec kl mean", ("decoder", "kl_mean")), ("random dec same top1", ("decoder", "same_top1")),
                        ("SmolLM2 kl mean", ("judges", imported, "kl_mean")),
                        ("SmolLM2 same top1", ("judges", imported, "same_top1")),
                        ("SmolLM2 ppl ratio", ("judges", imported, "ppl_ratio")),
                        ("off-grid kl mean", ("judges", off_grid, "kl_mean")),
                        ("off-grid same top1", ("judges", off_grid, "same_top1")),
                        ("off-grid ppl ratio", ("judges", off_grid, "ppl_ratio"))):
        cells = []
        for row in rows.values():
            value = row["gates"]
            for key in path:
                value = value.get(key) if isinstance(value, dict) else None
            cells.append(f"{'-' if value is None else format(value, '.4g'):>16}")
        out.append(f"{label:<22}" + "".join(cells))
    for p, row in rows.items():
        if row.get("gate_failed"):
            out.append(f"{p}: GATE FAILED (timed from an ungated copy): {row['gate_failed']}")
    if g:
        ours = rows["int4"]
        out.append(f"\nint4 vs genai int4 (same dims): per token {g['token64_ms'] / ours['token64_ms']:.2f}x, "
                   f"96 + 64 total {g['total_ms'] / ours['total_ms']:.2f}x (goals: >= 1.00x, >= 1.25x)")
    else:
        out.append(f"\ngenai int4 peer: {r['genai_reason']}")
    b = r["torch_bf16"]
    out.append("torch.compile + bf16 driving: " + (f"{b['p50_ms']:.1f} ms p50 ({fp32['graph_ms'] / b['p50_ms']:.2f}x "
                                                      f"vs our fp32 graph)" if "p50_ms" in b else b["skipped"]))
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
