"""Should the KV decoder run on OpenVINO? The bundle's fp32 decoder graph, one greedy commentary at a
time, on onnxruntime and on OpenVINO (f32 and bf16 hints), interleaved in one run.

    pip install 'rtvla-edge[openvino]'
    python benchmarks/openvino_decoder.py [--bundle DIR] [--tokens 32] [--rounds 5] [--threads 2]

The runtime keeps the decoder on onnxruntime by plan (the OpenVINO targets' [graph_providers]):
its KV loop binds onnxruntime values from step to step, which the OpenVINO backend does not offer.
This measures what that plan costs or saves. Both sides are fed the same way here, numpy in and
out with the cache concatenated by the graph (the traced decoder's contract), so the comparison is
of the two runtimes on the same graph, not of the runtime's bound loop (which is faster on
onnxruntime than this loop). Each commentary: a prefill of the bundle's latents (random, seeded)
and prompt, then --tokens greedy steps; the figures are medians of prefill ms and per-token ms.
Greedy tokens are compared between the backends (same graph, so any difference is arithmetic;
this random-init decoder's margins are tiny, so a bf16 divergence says nothing of a trained one).
Beside them, where the bench dir holds rtvla-small's int8 bundle (benchmarks/openvino_target.py
makes it), the runtime's own int8 decoder on onnxruntime (fused, its bound KV loop), the decoder the
OpenVINO targets ship: the bar an OpenVINO decoder would have to beat.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from _bundle import bench_dir, default_bundle
from _stamp import format_stamp, keep, stamp
from rtvla_edge.profiling.stamp import CpuContention
from rtvla_edge.runtime.cpu import cpu_int8_support
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.openvino_backend import open_openvino
from rtvla_edge.runtime.session import SessionConfig, open_session
from rtvla_edge.runtime.targets import load_target


SHIPPED = "onnxruntime int8, as shipped"


def numpy_decoder(session):
    """(feed) -> outputs by name, for onnxruntime's and the OpenVINO backend's sessions alike."""
    names = [o.name for o in session.get_outputs()]
    return lambda feed: dict(zip(names, session.run(names, feed)))


def commentary(run, graph: dict, prefix: np.ndarray, prompt: np.ndarray, tokens: int) -> tuple[list, float, list]:
    """One greedy commentary: (token ids, prefill ms, per-token ms)."""
    layers, heads, head_dim = graph["num_layers"], graph["num_kv_heads"], graph["head_dim"]
    past = {f"past_key_values.{i}.{kind}": np.zeros((1, heads, 0, head_dim), np.float32)
            for i in range(layers) for kind in ("key", "value")}
    ids, embeds, length, chosen, token_ms, prefill_ms = prompt[None], prefix[None], 0, [], [], 0.0
    for step in range(tokens + 1):
        new = embeds.shape[1] + ids.shape[1]
        feed = {"input_ids": ids, "inputs_embeds": embeds, "attention_mask": np.ones((1, length + new), np.int64),
                "position_ids": np.arange(length, length + new, dtype=np.int64)[None], **past}
        t0 = time.perf_counter()
        outputs = run(feed)
        ms = (time.perf_counter() - t0) * 1e3
        if step:
            token_ms.append(ms)
        else:
            prefill_ms = ms
        past = {name: outputs[name.replace("past_key_values", "present")] for name in past}
        next_id = int(outputs["logits"][0, -1].argmax())
        chosen.append(next_id)
        ids, embeds, length = np.array([[next_id]], np.int64), np.zeros((1, 0, prefix.shape[1]), np.float32), length + new
    return chosen[:tokens], prefill_ms, token_ms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", help="fp32 bundle (default: the cached rtvla-small bundle)")
    parser.add_argument("--tokens", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    import openvino

    bundle = open_bundle(args.bundle or default_bundle())
    graph = bundle.manifest["graphs"]["decoder"]
    if graph.get("attention", "traced") != "traced":
        raise SystemExit(f"{bundle.root}: its decoder is fused ({graph['attention']}): this compares the traced graph")
    rows = {"onnxruntime": numpy_decoder(open_session(bundle.path("decoder"), SessionConfig(threads=args.threads,
                                                                                            spin=False))[0])}
    for target in ("openvino", "openvino-bf16"):  # measured, not deployed: no gate needed to time it
        options = load_target(target).provider_options["openvino"]
        session = open_openvino(bundle.path("decoder"), None, options, args.threads, flush_denormals=True)
        rows[f"OpenVINO {session.precision}"] = numpy_decoder(session)
    rng = np.random.default_rng(0)
    num_latents = int(bundle.graphs["resampler"].output("latents").shape[1])
    latents = rng.standard_normal((num_latents, graph["hidden"])).astype(np.float32)
    prompt = np.asarray(bundle.language["prompt_ids"], np.int64)
    int8_dir = bench_dir() / f"{bundle.root.name}-int8"
    shipped = LanguageRunner(open_bundle(int8_dir), SessionConfig(threads=args.threads)) if int8_dir.is_dir() else None
    visual = rng.standard_normal((1, *bundle.graphs["resampler"].inputs[0].shape[1:])).astype(np.float32)
    for run in rows.values():
        commentary(run, graph, latents, prompt, 2)  # warm-up
    if shipped is not None:
        shipped.generate(visual, 2, stop_ids=())
    contention = CpuContention().start()
    prefill = {name: [] for name in rows}
    per_token = {name: [] for name in rows}
    tokens = {}
    for _ in range(args.rounds):
        for name, run in rows.items():
            ids, first_ms, steps_ms = commentary(run, graph, latents, prompt, args.tokens)
            tokens[name] = ids
            prefill[name].append(first_ms)
            per_token[name] += steps_ms
        if shipped is not None:
            said = shipped.generate(visual, args.tokens, stop_ids=())
            prefill.setdefault(SHIPPED, []).append(said.prefill_ms)
            per_token.setdefault(SHIPPED, []).extend(said.token_ms)
    record_stamp = stamp(threads=args.threads, providers=["CPUExecutionProvider", "OpenVINO CPU"], precision="fp32/bf16",
                         machine_load=contention.stop(), openvino=openvino.__version__, cpu_int8=cpu_int8_support())
    base = statistics.median(per_token["onnxruntime"])
    lines = [format_stamp(record_stamp),
             f"openvino {openvino.__version__}; other processes' CPU share "
             f"{record_stamp['machine_load']['others_cpu_share']:.3f}; {args.rounds} commentaries of {args.tokens} "
             f"tokens per row, interleaved; decoder of {bundle.root.name} ({graph['num_layers']} layers), prefill "
             f"{latents.shape[0]} latents + {len(prompt)} prompt ids; medians"]
    for name in per_token:
        token = statistics.median(per_token[name])
        same = (f"greedy tokens equal to onnxruntime's: "
                f"{sum(a == b for a, b in zip(tokens[name], tokens['onnxruntime']))}/{args.tokens}"
                if name in tokens else "its own graph and loop (prefill includes the resampler)")
        lines.append(f"  {name:<30} prefill {statistics.median(prefill[name]):7.2f} ms   per token {token:6.2f} ms "
                     f"({base / token:4.2f}x onnxruntime fp32)   {same}")
    if shipped is None:
        lines.append(f"  ({SHIPPED}: no {int8_dir}, not timed)")
    keep("\n".join(lines) + "\n", f"openvino_decoder-{record_stamp['cpu_int8'].get('int8_fast_path')}")


if __name__ == "__main__":
    main()
