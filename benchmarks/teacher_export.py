"""The true-size teacher's graphs, written each way an exporter could: wall time per phase, and the
largest difference from torch on the same inputs (the parity each way would have to pass).

    python benchmarks/teacher_export.py [--checkpoint simlingo.pt] [--only decoder|prefix]

Rows:
  decoder, traced          torch.onnx.export(dynamo=True, optimize=True): what export wrote before
  decoder, built fused     exporters.fused_decoder from the weights (GroupQueryAttention), in memory then
                           saved, and streamed into its data file as it is built (what export does now)
  prefix, dynamo optimized the InternViT prefix as export writes it
  prefix, dynamo plain     optimize=False: no onnxscript rewrites (faster to write, slower to run)
  prefix, TorchScript      dynamo=False, where this torch still has it

torch runs on one thread, as in export (the prefix is written in a child beside the decoder); the
ONNX runs use 2 threads: "run s" is the median of 2 runs after an untimed first, on the batch of 2
the max-abs column compares (the decoder: a prefill of 8 embeddings and 4 ids). Without --checkpoint, a seeded `simlingo` is initialised into a temporary
directory first (not timed). Results go to benchmarks/results/teacher_export-<int8 path>.txt.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import io
import logging
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from _bundle import progress
from _stamp import format_stamp, keep, stamp
from rtvla_edge.exporters.decoder import DecoderGraph, decoder_example, decoder_spec
from rtvla_edge.exporters.fused_decoder import fused_decoder_graph
from rtvla_edge.exporters.manifest import MAX_POSITIONS
from rtvla_edge.exporters.onnx_graph import _group_dynamic, dynamic_shapes_for, save_graph
from rtvla_edge.exporters.teacher import PrefixGraph, prefix_spec
from rtvla_edge.runtime.cpu import cpu_int8_support

RUNS = 2  # timed runs per graph after its first (the prefix's take ~8 s each at batch 2)


def trace(module, args, spec, *, dynamo: bool, optimize: bool) -> onnx.ModelProto:
    names = [t.name for t in spec.inputs]
    outputs = [t.name for t in spec.outputs]
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if dynamo:
            return torch.onnx.export(module.eval(), args, dynamo=True, opset_version=18, input_names=names,
                                     output_names=outputs, optimize=optimize, verbose=False,
                                     dynamic_shapes=_group_dynamic(dynamic_shapes_for(spec, names), names, module)
                                     ).model_proto
        buffer = io.BytesIO()
        axes = {t.name: {i: d for i, d in enumerate(t.shape) if isinstance(d, str)} for t in spec.inputs + spec.outputs}
        torch.onnx.export(module.eval(), args, buffer, dynamo=False, opset_version=18, input_names=names,
                          output_names=outputs, dynamic_axes={k: v for k, v in axes.items() if v})
        return onnx.load_from_string(buffer.getvalue())


def write(label: str, make, spec, directory: Path, checked: bool, feed: dict, reference: dict) -> dict:
    t0 = time.perf_counter()
    model = make()
    t1 = time.perf_counter()
    spec.external_data = []
    save_graph(model, spec, directory, {}, checked=checked)
    t2 = time.perf_counter()
    del model
    options = ort.SessionOptions()
    options.intra_op_num_threads = 2
    session = ort.InferenceSession(str(directory / spec.file), options, providers=["CPUExecutionProvider"])
    t3 = time.perf_counter()
    got = dict(zip([o.name for o in session.get_outputs()], session.run(None, feed)))  # untimed: the first run
    runs = []
    for _ in range(RUNS):
        start = time.perf_counter()
        session.run(None, feed)
        runs.append(time.perf_counter() - start)
    diff = max(float(np.abs(got[name] - value).max()) for name, value in reference.items())
    row = {"graph": label, "build_s": t1 - t0, "save_and_check_s": t2 - t1, "session_s": t3 - t2,
           "run_s": float(np.median(runs)),
           "max_abs_vs_torch": diff, "nodes": len(onnx.load(str(directory / spec.file), load_external_data=False).graph.node)}
    progress(f"{label}: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()
                                      if k != "graph"))
    for path in directory.iterdir():
        path.unlink()
    return row


def decoder_rows(teacher, directory: Path) -> list[dict]:
    llm = teacher.llm
    spec = decoder_spec(teacher.cfg.llm, with_hidden=True)
    gen = torch.Generator().manual_seed(0)
    embeds, ids = torch.randn(1, 8, spec.metadata["hidden"], generator=gen), torch.randint(0, 151655, (1, 4), generator=gen)
    layers = spec.metadata["num_layers"]
    empty = np.zeros((1, spec.metadata["num_kv_heads"], 0, spec.metadata["head_dim"]), np.float32)
    feed = {"input_ids": ids.numpy(), "inputs_embeds": embeds.numpy(), "attention_mask": np.ones((1, 12), np.int64),
            "position_ids": np.arange(12)[None], **{f"past_key_values.{i}.{kind}": empty for i in range(layers)
                                                   for kind in ("key", "value")}}
    with torch.no_grad():
        outputs = DecoderGraph(llm, with_hidden=True)(ids, embeds, torch.ones(1, 12, dtype=torch.int64),
                                                       torch.arange(12)[None], *[torch.from_numpy(empty)] * (2 * layers))
    reference = {"logits": outputs[0].numpy(), "hidden_states": outputs[-1].numpy()}
    return [
        write("decoder, traced (dynamo, optimize)", lambda: trace(DecoderGraph(llm, with_hidden=True),
                                                                   decoder_example(teacher.cfg.llm), spec,
                                                                   dynamo=True, optimize=True),
              spec, directory, True, feed, reference),
        write("decoder, built fused, in memory", lambda: fused_decoder_graph(llm, max_positions=MAX_POSITIONS,
                                                                             with_hidden=True),
              spec, directory, False, feed, reference),
        # as export writes it: every weight streamed into the data file as it is built
        write("decoder, built fused, streamed", lambda: fused_decoder_graph(
            llm, max_positions=MAX_POSITIONS, with_hidden=True, external_data=directory / f"{spec.file}.data"),
              spec, directory, False, feed, reference),
    ]


def prefix_rows(teacher, directory: Path) -> list[dict]:
    module, spec = PrefixGraph(teacher).eval(), prefix_spec(teacher.cfg)
    example = teacher.example_inputs(batch=2)
    args = (example["image"], example["speed"], example["target_points"])
    feed = {name: tensor.numpy() for name, tensor in zip(("image", "speed", "target_points"), args)}
    with torch.no_grad():
        reference = {"prefix_embeds": module(*args)[0].numpy()}
    rows = []
    for label, dynamo, optimize in (("prefix, dynamo optimized", True, True), ("prefix, dynamo plain", True, False),
                                    ("prefix, TorchScript", False, False)):
        try:
            rows.append(write(label, lambda: trace(module, args, spec, dynamo=dynamo, optimize=optimize), spec,
                              directory, True, feed, reference))
        except Exception as exc:  # an exporter this torch lacks, or one that cannot take the graph: the row says so
            rows.append({"graph": label, "failed": f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"})
            progress(f"{label}: failed: {rows[-1]['failed']}")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path)
    parser.add_argument("--only", choices=("decoder", "prefix"))
    args = parser.parse_args()
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    torch.set_num_threads(1)
    from rtvla_edge.models.checkpoint import init_checkpoint, load_checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = args.checkpoint
        if checkpoint is None:
            checkpoint = Path(tmp) / "simlingo.pt"
            progress(f"init simlingo (seed 0) -> {checkpoint}")
            init_checkpoint("simlingo", checkpoint, seed=0)
        teacher = load_checkpoint(checkpoint).model.eval()
        directory = Path(tmp) / "graphs"
        directory.mkdir()
        record = stamp(threads=1, providers=["CPUExecutionProvider"], int8_path=cpu_int8_support()["int8_fast_path"])
        rows = (decoder_rows(teacher, directory) if args.only != "prefix" else []) + \
               (prefix_rows(teacher, directory) if args.only != "decoder" else [])
    record["load_average_end"] = os.getloadavg()[0]
    lines = [f"# python benchmarks/teacher_export.py{' --only ' + args.only if args.only else ''}",
             format_stamp(record), f"int8 path: {record['int8_path']}; load average at the end {record['load_average_end']:.2f}",
             "", f"{'graph':<36} {'build s':>8} {'save+check s':>13} {'session s':>10} {'run s':>6} "
                 f"{'nodes':>6} {'max abs vs torch':>17}"]
    for row in rows:
        if "failed" in row:
            lines.append(f"{row['graph']:<36} failed: {row['failed']}")
            continue
        lines.append(f"{row['graph']:<36} {row['build_s']:>8.1f} {row['save_and_check_s']:>13.1f} {row['session_s']:>10.1f} "
                     f"{row['run_s']:>6.2f} {row['nodes']:>6} {row['max_abs_vs_torch']:>17.2e}")
    text = "\n".join(lines) + "\n"
    keep(text, f"teacher_export-{record['int8_path']}")


if __name__ == "__main__":
    main()
