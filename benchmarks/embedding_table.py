"""What the int4 decoder's token-embedding lookup costs, per way of serving it.

    flock /work/coord/heavy.lock python benchmarks/embedding_table.py [--bundle DIR] [--threads 2] [--repeats 5]

The LM head is 4-bit MatMulNBits in all three; the lookup is served from
    shared  the LM head's own 4-bit table (GatherBlockQuantized over a Reshape of its bytes): one table
    fp16    its own fp16 copy of the 151,655-row table (Gather + Cast)
    fp32    the exported fp32 table (Gather), as a bundle without the pass would carry it
Per variant: decoder file size, ms/token and the 96-id prefill (interleaved across variants,
medians after warm-up), resident memory of a fresh process that opens the graph and decodes, and
whether its greedy tokens equal the shared variant's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _bundle import default_bundle
from _stamp import format_stamp, stamp

VARIANTS = ("shared", "fp16", "fp32")

RSS = """
import json, sys, numpy as np, onnxruntime as ort
from rtvla_edge.runtime.language import KVDecoder
from rtvla_edge.runtime.session import SessionConfig, session_options
kv = KVDecoder(ort.InferenceSession(sys.argv[1], session_options(SessionConfig(threads=int(sys.argv[3]))),
               providers=["CPUExecutionProvider"]), json.loads(sys.argv[2]))
out, cache = kv.step(np.arange(96)[None], kv.no_embeds(1), kv.empty_cache(1))
for _ in range(8):
    out, cache = kv.step(out["logits"].argmax(-1)[:, None], kv.no_embeds(1), cache)
s = dict(l.split(":", 1) for l in open("/proc/self/status") if ":" in l)
print(int(s["VmRSS"].split()[0]) * 1024)
"""


def main() -> None:
    import onnx
    import onnxruntime as ort

    from rtvla_edge.quantize.language import quantize_weights
    from rtvla_edge.runtime.kv_decoder import KVDecoder
    from rtvla_edge.runtime.manifest import open_bundle
    from rtvla_edge.runtime.session import SessionConfig, session_options

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    bundle = open_bundle(args.bundle or default_bundle())
    graph = bundle.manifest["graphs"]["decoder"]
    scratch = Path(tempfile.mkdtemp(prefix="embedding-table-"))
    paths, recipes = {}, {}
    for variant in VARIANTS:
        model = onnx.load(str(bundle.path("decoder")))
        recipes[variant] = quantize_weights(model, 4, embedding=variant)["embedding"]
        paths[variant] = scratch / f"decoder-{variant}.onnx"
        onnx.save_model(model, str(paths[variant]))
    sessions = {v: KVDecoder(ort.InferenceSession(str(p), session_options(SessionConfig(threads=args.threads)),
                                                  providers=["CPUExecutionProvider"]), graph) for v, p in paths.items()}
    prompt = np.random.default_rng(1).integers(0, graph["vocab_size"], (1, 96))
    samples = {v: {"prefill_ms": [], "token_ms": []} for v in VARIANTS}
    tokens = {}
    for round_ in range(args.repeats + 1):
        for v, kv in sessions.items():
            t0 = time.perf_counter()
            out, cache = kv.step(prompt, kv.no_embeds(1), kv.empty_cache(1))
            prefill = time.perf_counter() - t0
            steps, ids = [], []
            for _ in range(32):
                s0 = time.perf_counter()
                ids.append(int(out["logits"].argmax()))
                out, cache = kv.step(np.array([[ids[-1]]]), kv.no_embeds(1), cache)
                steps.append(time.perf_counter() - s0)
            tokens[v] = ids
            if round_:
                samples[v]["prefill_ms"].append(prefill * 1e3)
                samples[v]["token_ms"].append(statistics.median(steps) * 1e3)
    rows = {}
    for v in VARIANTS:
        rss = int(subprocess.run([sys.executable, "-c", RSS, str(paths[v]), json.dumps(graph), str(args.threads)],
                                 check=True, capture_output=True, text=True).stdout)
        rows[v] = {"lookup": recipes[v], "file_mb": paths[v].stat().st_size / 1e6, "rss_mb": rss / 1e6,
                   **{k: statistics.median(x) for k, x in samples[v].items()},
                   "same_tokens_as_shared": tokens[v] == tokens["shared"]}
    record = {"stamp": stamp(threads=args.threads, providers=["CPUExecutionProvider"], precision="int4",
                             bundle=str(bundle.root), repeats=args.repeats), "rows": rows}
    if args.json:
        print(json.dumps(record, indent=2))
        return
    print(format_stamp(record["stamp"]))
    print(f"{'lookup':<8} {'decoder MB':>10} {'resident MB':>11} {'ms/token':>9} {'prefill96 ms':>12}  same tokens")
    for v, r in rows.items():
        print(f"{v:<8} {r['file_mb']:10.1f} {r['rss_mb']:11.0f} {r['token_ms']:9.2f} {r['prefill_ms']:12.1f}  "
              f"{r['same_tokens_as_shared']}   ({r['lookup']})")


if __name__ == "__main__":
    sys.exit(main())
