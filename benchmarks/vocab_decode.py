"""Per-token decode with a pruned commentary vocabulary against the full 151,655-id head, side by side.

    python benchmarks/vocab_decode.py [--tokenizer T] [--size 8192] [--tokens 64] [--repeats 5]
                                      [--extra NAME=BUNDLE ...] [--threads N] [--json]

Bundles (made once, cached under $RTVLA_BENCH_DIR, default ~/.cache/rtvla-edge/bench, from the
same seed-0 rtvla-small checkpoint):
    full     rtvla-small/, the benchmarks' default bundle
    pruned   rtvla-small-vocab<size>/, `export --vocab` with a vocabulary built from 20,000 seeded
             utterances of commentary_text.py (all phrases) filled to --size ids
    full-int4, pruned-int4   with --int4: both with the decoder through the precision ladder's
             int4 decoder conversion (the fused graph, MatMulNBits 4-bit with the LM head), for
             timing only (see int4_bundle)
`--extra NAME=BUNDLE` adds rows; each row's precision and vocabulary size come from its manifest,
and its ratio is against the full-vocabulary row of the same precision when there is one.

Every repeat runs each bundle once, interleaved (a generation of 1 + --tokens steps, stop ids
disabled), after one warm-up generation each; per-token figures are medians over all repeats'
decode steps. Also printed: decoder.onnx size, the share of other processes' CPU time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

from _bundle import bench_dir, default_bundle, progress
from _stamp import format_stamp, stamp
from commentary_text import utterances
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.session import SessionConfig, physical_cores

DEFAULT_TOKENIZER = Path(__file__).resolve().parents[2] / "shared" / "data" / "qwen2-tokenizer.json"


def commentary_vocabulary(tokenizer_path: Path, size: int, directory: Path) -> Path:
    from rtvla_edge.core.config import LanguageConfig
    from rtvla_edge.runtime.tokenizer import load_tokenizer
    from rtvla_edge.vocab.build import build_vocabulary

    path = directory / f"vocab-{size}.json"
    tokenizer = load_tokenizer(tokenizer_path)
    language = LanguageConfig()
    vocab = build_vocabulary(tokenizer.encode_lines(list(utterances(20000, "all", seed=0))), tokenizer,
                             prompt_ids=language.prompt_ids, stop_ids=language.stop_ids, model_vocab_size=151655,
                             fill_to=size, source={"method": "text", "inputs": ["commentary_text.py all seed 0 x20000"]})
    vocab.save(path, force=True)
    return path


def pruned_bundle(tokenizer: Path, size: int) -> Path:
    """rtvla-small exported with a `size`-id vocabulary, re-exported when the cached one differs."""
    from rtvla_edge.core.errors import BundleError, VocabError
    from rtvla_edge.runtime.vocabulary import load_vocabulary

    default_bundle()  # also makes the seed-0 checkpoint both bundles come from
    directory = bench_dir()
    vocab_path = commentary_vocabulary(tokenizer, size, directory)
    bundle = directory / f"rtvla-small-vocab{size}"
    try:
        entry = open_bundle(bundle).language.get("vocab") or {}
        if entry.get("ids_sha256") == load_vocabulary(vocab_path).sha256:
            return bundle
    except (BundleError, VocabError) as exc:  # a missing or stale cache is rebuilt, and said so
        progress(f"cached bundle {bundle} is unusable ({exc}); exporting")
    from rtvla_edge.exporters.bundle import export_bundle

    export_bundle(directory / "rtvla-small.pt", bundle, samples=1, force=True, tokenizer=tokenizer, vocab=vocab_path,
                  progress=progress)
    return bundle


def int4_bundle(source: Path) -> Path:
    """`source` with its decoder through the precision ladder's int4 decoder conversion
    (`rtvla_edge.quantize.convert.convert_graph`: the fused graph rebuilt from the seed-0 checkpoint,
    MatMulNBits 4-bit, block 32, accuracy level 4, the LM head included, the lookup served from its
    bytes), cached as <source>-int4-decoder.

    For timing only: the ladder's own `quantize` also gates the result, and on these random weights
    the int4 decoder's token agreement is no judge (random decoders have near-tied logits). The
    manifest says so ("parity": null, a "benchmark_only" note).
    """
    import shutil

    from rtvla_edge.core.errors import BundleError
    from rtvla_edge.core.paths import sha256_file
    from rtvla_edge.exporters.manifest import write_manifest
    from rtvla_edge.models.checkpoint import load_checkpoint
    from rtvla_edge.quantize.convert import DecoderSource, convert_graph, describe_graph, set_precision_metadata
    from rtvla_edge.quantize.language import DECODER_LAYOUT
    from rtvla_edge.runtime.binding import bind_graphs
    from rtvla_edge.runtime.manifest import MANIFEST_NAME

    out = source.with_name(source.name + "-int4-decoder")
    source_hash = sha256_file(source / MANIFEST_NAME)
    try:
        made = open_bundle(out).manifest.get("benchmark_only", {})
        if made.get("derived_from") == source_hash and made.get("decoder", {}).get("layout") == DECODER_LAYOUT:
            return out
    except BundleError as exc:
        progress(f"cached bundle {out} is unusable ({exc}); deriving")
    progress(f"int4 decoder for {source.name}")
    fp32 = open_bundle(source)
    decoder = load_checkpoint(bench_dir() / "rtvla-small.pt").model.decoder
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(source, out, ignore=shutil.ignore_patterns("reports"))
    manifest = json.loads(json.dumps(fp32.manifest))
    entry = manifest["graphs"]["decoder"]
    recipe = convert_graph("decoder", "int4", source / entry["file"], out / entry["file"], calibration=None, limits={},
                           decoder=DecoderSource.of(decoder, fp32))
    describe_graph(entry, "int4", recipe)
    manifest.update(precision="int4", parity=None, benchmark_only={
        "derived_from": source_hash, "decoder": recipe,
        "note": "decoder int4 for timing only, not gated (random weights fail the token gates)"})
    manifest["files"] = {}  # rehash everything: write_manifest keeps the hashes it is given
    for graph in manifest["graphs"].values():  # drop the source manifest's digest, then bind to this one
        set_precision_metadata(out / graph["file"], graph.get("precision", "fp32"))
    bind_graphs(out, manifest)
    write_manifest(out, manifest)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tokenizer", type=Path, default=DEFAULT_TOKENIZER)
    parser.add_argument("--size", type=int, default=8192, help="kept ids of the pruned vocabulary")
    parser.add_argument("--tokens", type=int, default=64, help="decode steps per generation")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--int4", action="store_true", help="also time int4 derivations of both bundles")
    parser.add_argument("--extra", action="append", default=[], metavar="NAME=BUNDLE")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads (default: physical cores)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    threads = args.threads or physical_cores()
    bundles = {"full": default_bundle(), "pruned": pruned_bundle(args.tokenizer, args.size)}
    if args.int4:
        bundles.update({f"{name}-int4": int4_bundle(path) for name, path in list(bundles.items())})
    bundles.update(dict(item.split("=", 1) for item in args.extra))
    runners = {name: LanguageRunner(open_bundle(path), SessionConfig(threads=threads)) for name, path in bundles.items()}
    visual = np.random.default_rng(0).standard_normal((1, *next(iter(runners.values())).visual_shape), np.float32)

    contention = CpuContention().start()
    token_ms = {name: [] for name in runners}
    prefill_ms = {name: [] for name in runners}
    for repeat in range(args.repeats + 1):  # the first round is the warm-up
        for name, runner in runners.items():
            commentary = runner.generate(visual, args.tokens + 1, stop_ids=())
            if repeat:
                token_ms[name] += commentary.token_ms
                prefill_ms[name].append(commentary.prefill_ms)
    machine = contention.stop()

    rows = []
    for name, runner in runners.items():
        manifest = runner.bundle.manifest
        vocab = manifest["language"].get("vocab")
        rows.append({"name": name, "bundle": str(bundles[name]), "precision": manifest["precision"],
                     "vocab_size": vocab["size"] if vocab else manifest["model"]["config"]["decoder"]["vocab_size"],
                     "pruned": vocab is not None, "token_ms_p50": statistics.median(token_ms[name]),
                     "token_ms_p10": float(np.percentile(token_ms[name], 10)),
                     "token_ms_p90": float(np.percentile(token_ms[name], 90)),
                     "prefill_ms_p50": statistics.median(prefill_ms[name]),
                     "decoder_mb": runner.bundle.path("decoder").stat().st_size / 1e6})
    for row in rows:
        same = [r for r in rows if not r["pruned"] and r["precision"] == row["precision"]]
        row["speedup_vs_full_same_precision"] = same[0]["token_ms_p50"] / row["token_ms_p50"] if same else None
        # The fastest decile: a step's own cost when other processes' bursts are the noise.
        row["speedup_p10_vs_full_same_precision"] = same[0]["token_ms_p10"] / row["token_ms_p10"] if same else None
        row["speedup_vs_full_fp32"] = rows[0]["token_ms_p50"] / row["token_ms_p50"]
    record = {"stamp": stamp(threads=threads, providers=runners["full"].status[1].in_use, machine_load=machine,
                             tokens=args.tokens, repeats=args.repeats), "rows": rows}
    if args.json:
        print(json.dumps(record, indent=2))
        return
    print(format_stamp(record["stamp"]))
    print(f"other processes' CPU share {machine['others_cpu_share']}; rtvla-small decoder, batch 1, "
          f"{args.tokens} decode steps x {args.repeats} interleaved repeats, medians")
    print(f"  {'bundle':<12} {'precision':<9} {'ids':>7} {'decoder.onnx':>12} {'prefill':>9} {'ms/token':>9} "
          f"{'p10':>6} {'p90':>6} {'vs full, same precision (p10)':>30} {'vs full fp32':>13}")
    for r in rows:
        same = "-" if r["speedup_vs_full_same_precision"] is None else (
            f"{r['speedup_vs_full_same_precision']:.2f}x ({r['speedup_p10_vs_full_same_precision']:.2f}x)")
        print(f"  {r['name']:<12} {r['precision']:<9} {r['vocab_size']:>7,} {r['decoder_mb']:>9.1f} MB "
              f"{r['prefill_ms_p50']:>6.1f} ms {r['token_ms_p50']:>6.2f} ms {r['token_ms_p10']:>6.2f} "
              f"{r['token_ms_p90']:>6.2f} {same:>30} {r['speedup_vs_full_fp32']:>12.2f}x")


if __name__ == "__main__":
    sys.exit(main())
