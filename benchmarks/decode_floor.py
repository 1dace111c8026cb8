"""Language decoding against this machine's floor: per-token time, its flatness, a last-position prefill.

    python benchmarks/decode_floor.py [--bundle DIR] [--threads N] [--repeats 5] [--json]

1. Floor. A greedy decode step at batch 1 must read every decoder weight once (the LM head reads the
   whole tied 151,655-row table, the embedding lookup one row of it) plus the KV cache so far.
   Those bytes over the read rate of the kernel the decoder reads them with are the step's floor:
       bandwidth = the fastest of 5 timed batch-1 calls of onnxruntime's own weight kernel for the
       decoder's precision (fp32 MatMul GEMV, or MatMulNBits 8/4-bit at accuracy_level 4) over a
       weight of the decoder's own size (`_floor.GemvProbe`), probed before and after the timed
       generations (on a shared machine the bandwidth left to us varies from minute to minute, and
       a floor takes the best of it), never right before one.
   The previous probe, `np.max` over a 1 GiB array, is still printed beside it: one thread of SIMD
   compares read ~15 GB/s under load here while onnxruntime's GEMV read 32.7 GB/s, so a floor from
   np.max was about twice too lenient.
2. Flatness. 100 decode steps after the prefill, repeated; steps 1-10 against steps 91-100 must
   agree within 10 %. With the prefix never recomputed a step only adds one KV row to read, so time
   must not grow with position. Per step index two estimates over the repeats: the median (what a
   caller sees) and the fastest (the step's own cost: on a shared machine other work only ever
   adds time, and it comes and goes in bursts longer than a generation). The verdict uses the
   fastest, the median is printed beside it.
3. Prefill. The decoder emits logits for the last position only (manifest shape [batch, 1, V]). If
   it computed the LM head at every position, a prefill of P positions would need at least
   P x 2 x hidden x V FLOPs, timed here at the matmul throughput numpy reaches on this machine;
   the measured prefill must be well under that.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from _bundle import default_bundle
from _floor import GemvProbe, decoder_weight_bytes, kind_of
from _stamp import format_stamp, stamp
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.session import SessionConfig, physical_cores

FLATNESS_LIMIT = 0.10
DECODE_STEPS = 100
BANDWIDTH_BYTES = 1 << 30  # 32x a 32 MiB L3: no cache holds it


class BandwidthProbe:
    """The best read rate seen over one large float32 array, probed whenever `probe()` is called."""

    def __init__(self, threads: int, nbytes: int = BANDWIDTH_BYTES):
        self.data = np.ones(nbytes // 4, np.float32)  # touched once here: no page faults when timed
        self.thread_counts = sorted({1, threads})
        self.best = 0.0  # bytes/s
        self.best_threads = 1

    def probe(self, repeats: int = 5) -> None:
        for count in self.thread_counts:
            chunks = np.array_split(self.data, count)
            with ThreadPoolExecutor(count) as pool:
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    list(pool.map(np.max, chunks))
                    rate = self.data.nbytes / (time.perf_counter() - t0)
                    if rate > self.best:
                        self.best, self.best_threads = rate, count


def matmul_flops(rows: int, hidden: int, repeats: int = 5) -> float:
    """FLOP/s of a (rows, hidden) x (hidden, 16384) float32 matmul, numpy's BLAS (best of `repeats`)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((rows, hidden), np.float32)
    b = rng.standard_normal((hidden, 16384), np.float32)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * rows * hidden * 16384 / best


def per_step_ms(runner: LanguageRunner, visual: np.ndarray, repeats: int) -> np.ndarray:
    """(repeats, DECODE_STEPS) ms of each decode step, after one untimed generation."""
    runner.generate(visual, DECODE_STEPS + 1, stop_ids=())
    return np.array([runner.generate(visual, DECODE_STEPS + 1, stop_ids=()).token_ms for _ in range(repeats)])


def prefill_ms(runner: LanguageRunner, visual: np.ndarray, repeats: int) -> float:
    """Median ms of the decoder's prefill alone (latents + prompt, past 0), without the resampler."""
    kv, latents, prompt = runner.kv, runner.latents(visual), runner.prompt(1)
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        kv.step(prompt, latents, kv.empty_cache(1))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="bundle directory (default: the cached rtvla-small bundle)")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads (default: physical cores)")
    parser.add_argument("--repeats", type=int, default=5, help="timed generations of 100 decode steps")
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    args = parser.parse_args()
    bundle = open_bundle(args.bundle or default_bundle())
    threads = args.threads or physical_cores()
    runner = LanguageRunner(bundle, SessionConfig(threads=threads))
    visual = np.random.default_rng(0).standard_normal((1, *runner.visual_shape), np.float32)

    kind = kind_of(bundle.manifest)
    # The same bytes as a decode step reads, so the probe meets the same cache (see _floor.GemvProbe).
    gemv = GemvProbe(kind, threads, nbytes=decoder_weight_bytes(bundle.path("decoder")))
    numpy_max = BandwidthProbe(threads)
    gemv.probe()
    numpy_max.probe()
    steps = per_step_ms(runner, visual, args.repeats)
    gemv.probe()
    numpy_max.probe()
    typical, fastest = np.median(steps, axis=0), steps.min(axis=0)  # per step index, over repeats
    early, late = float(np.median(fastest[:10])), float(np.median(fastest[90:100]))
    typical_early, typical_late = float(np.median(typical[:10])), float(np.median(typical[90:100]))
    token_ms, fastest_token_ms = float(np.median(typical)), float(np.median(fastest))
    prefill = prefill_ms(runner, visual, args.repeats)

    kv = runner.kv
    prefix = runner.latents(visual).shape[1] + len(runner.prompt_ids)
    kv_bytes = 2 * kv.layers * kv.kv_heads * kv.head_dim * 4 * (prefix + DECODE_STEPS // 2)  # mid-sequence
    step_bytes = decoder_weight_bytes(bundle.path("decoder")) + kv_bytes
    bandwidth = gemv.best
    floor_ms = step_bytes / bandwidth * 1e3
    numpy_floor_ms = step_bytes / numpy_max.best * 1e3
    graph = bundle.manifest["graphs"]["decoder"]
    vocab = graph.get("logits_size", graph["vocab_size"])  # a pruned vocabulary's head is its kept ids
    flops = matmul_flops(prefix, kv.hidden)
    full_head_ms = prefix * 2 * kv.hidden * vocab / flops * 1e3
    logits_shape = runner.decoder.get_outputs()[0].shape

    record = {
        "stamp": stamp(threads=threads, providers=runner.status[1].in_use, precision=kind, bundle=str(bundle.root),
                       profile=bundle.manifest["model"]["profile"], repeats=args.repeats),
        "token_ms": token_ms,
        "floor_ms": floor_ms,
        "token_over_floor": token_ms / floor_ms,
        "fastest_token_ms": fastest_token_ms,
        "fastest_token_over_floor": fastest_token_ms / floor_ms,
        "step_bytes": step_bytes,
        "bandwidth_gb_s": bandwidth / 1e9,
        "bandwidth_probe": f"onnxruntime batch-1 {kind} weight kernel, {gemv.weight_bytes / 2**20:.0f} MiB weight "
                           f"(the decoder's own size)",
        "decoder_precision": kind,
        "numpy_max_gb_s": numpy_max.best / 1e9,
        "numpy_max_threads": numpy_max.best_threads,
        "numpy_max_floor_ms": numpy_floor_ms,
        "steps_1_10_ms": early,
        "steps_91_100_ms": late,
        "flatness": late / early - 1,
        "flat": abs(late / early - 1) <= FLATNESS_LIMIT,
        "typical_steps_1_10_ms": typical_early,
        "typical_steps_91_100_ms": typical_late,
        "prefill_positions": prefix,
        "prefill_ms": prefill,
        "full_sequence_head_floor_ms": full_head_ms,
        "matmul_gflop_s": flops / 1e9,
        "logits_shape": logits_shape,
        "last_position_only": logits_shape[1] == 1 and prefill < full_head_ms,
        "raw_step_ms": steps.tolist(),
    }
    if args.json:
        print(json.dumps(record, indent=2))
        return
    r = record
    print(format_stamp(r["stamp"]))
    print(f"{r['stamp']['profile']} decoder, batch 1, {args.repeats} x {DECODE_STEPS} decode steps "
          f"(per step index: median / fastest over the repeats):")
    print(f"  per token                       {token_ms:8.2f} / {fastest_token_ms:.2f} ms")
    print(f"  floor: {step_bytes / 1e6:.1f} MB / {r['bandwidth_gb_s']:.1f} GB/s ({r['bandwidth_probe']}) "
          f"= {floor_ms:.2f} ms  -> {r['token_over_floor']:.2f}x / {r['fastest_token_over_floor']:.2f}x the floor")
    print(f"  (np.max read {r['numpy_max_gb_s']:.1f} GB/s on {r['numpy_max_threads']} thread(s) would put the floor at "
          f"{numpy_floor_ms:.2f} ms: the old, too lenient probe)")
    print(f"  steps 1-10 {typical_early:.2f} / {early:.2f} ms, steps 91-100 {typical_late:.2f} / {late:.2f} ms: "
          f"{100 * (typical_late / typical_early - 1):+.1f} % / {100 * r['flatness']:+.1f} % "
          f"({'flat' if r['flat'] else 'NOT flat'} by the fastest, limit {100 * FLATNESS_LIMIT:.0f} %)")
    print(f"  prefill of {prefix} positions {prefill:.2f} ms; logits {logits_shape}; an LM head at every position "
          f"would need >= {full_head_ms:.1f} ms at {r['matmul_gflop_s']:.0f} GFLOP/s -> "
          f"{'last position only' if r['last_position_only'] else 'NOT last-position-only'}")


if __name__ == "__main__":
    sys.exit(main())
