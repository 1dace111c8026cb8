"""Student commentary with the KV cache against re-running the whole sequence for every token.

    python benchmarks/kv_vs_recompute.py [--bundle DIR] [--tokens 16,64,128] [--iters 3] [--json]

Both decode greedily from the same visual tokens with stop ids disabled, so both produce exactly N
tokens (and the same ones: checked). KV: `LanguageRunner.generate` (prefill once, one id per step).
Recompute: SimLingo's as-shipped strategy on the student, every step a fresh pass over
[latents; prompt; tokens so far] (`LanguageRunner.logits_without_cache`). Both include the
resampler. Timed by `rtvla_edge.profiling`'s harness; the figure per N: recompute / KV median.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from _language import open_language
from _stamp import format_stamp, stamp
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.profiling.timing import measure
from rtvla_edge.runtime.language import LanguageRunner


def recompute_tokens(runner: LanguageRunner, visual: np.ndarray, tokens: int) -> np.ndarray:
    latents = runner.latents(visual)
    ids = np.zeros((1, 0), np.int64)
    for _ in range(tokens):
        next_id = runner.token_ids(runner.logits_without_cache(latents, ids).argmax(axis=-1).astype(np.int64))
        ids = np.concatenate([ids, next_id[:, None]], axis=1)
    return ids


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="bundle directory (default: the cached rtvla-small bundle)")
    parser.add_argument("--tokens", default="16,64,128", help="commentary lengths, comma-separated")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads (default: physical cores)")
    parser.add_argument("--iters", type=int, default=3, help="timed runs per length and strategy")
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    args = parser.parse_args()
    bundle, threads, runner, visual = open_language(args.bundle, args.threads)

    contention = CpuContention().start()
    rows = []
    for tokens in (int(t) for t in args.tokens.split(",")):
        def kv_run():
            runner.generate(visual, tokens, stop_ids=())

        def recompute_run():
            recompute_tokens(runner, visual, tokens)

        # The token check runs both strategies once at this length: it is their warm-up.
        same = np.array_equal(runner.generate(visual, tokens, stop_ids=()).tokens, recompute_tokens(runner, visual, tokens))
        kv = measure(kv_run, warmup=0, iters=args.iters).stats
        full = measure(recompute_run, warmup=0, iters=args.iters).stats
        rows.append({"tokens": tokens, "kv_p50_ms": kv.p50_ms, "recompute_p50_ms": full.p50_ms,
                     "speedup_kv_over_recompute": full.p50_ms / kv.p50_ms, "same_tokens": same,
                     "kv": kv.to_json(), "recompute": full.to_json()})
    record = {"stamp": stamp(threads=threads, providers=runner.status[1].in_use, bundle=str(bundle.root),
                             profile=bundle.manifest["model"]["profile"], machine_load=contention.stop()),
              "rows": rows}
    if args.json:
        print(json.dumps(record, indent=2))
        return
    print(format_stamp(record["stamp"]))
    print(f"{record['stamp']['profile']} commentary, batch 1, medians of {args.iters} runs after one of each:")
    print(f"  {'tokens':>6}  {'KV cache':>10}  {'recompute':>10}  {'speedup':>8}  same tokens")
    for r in rows:
        print(f"  {r['tokens']:>6}  {r['kv_p50_ms']:8.1f} ms  {r['recompute_p50_ms']:8.1f} ms  "
              f"{r['speedup_kv_over_recompute']:7.1f}x  {'yes' if r['same_tokens'] else 'NO'}")


if __name__ == "__main__":
    sys.exit(main())
