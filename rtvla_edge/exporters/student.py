"""The student's three graphs: driving (real-time), resampler, and one KV-cached decoder.

    driving.onnx    image, speed, target_points -> path, speed_waypoints, visual_tokens
    resampler.onnx  visual_tokens -> latents (the decoder's prefix embeddings)
    decoder.onnx    input_ids, inputs_embeds, attention_mask, position_ids, past_key_values.{i}.key|value
                    -> logits (last position only), present.{i}.key|value

The decoder serves prefill (past length 0, prefix = latents, ids = prompt) and decode steps
(prefix length 0, one id, the previous present as past) with the same weights, stored once; the
decoder graph itself is shared with the teacher (`rtvla_edge.exporters.decoder`).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from rtvla_edge.core.config import StudentConfig
from rtvla_edge.core.errors import ExportError
from rtvla_edge.exporters.decoder import DecoderGraph, decoder_example, decoder_spec, lm_head
from rtvla_edge.exporters.onnx_graph import GraphSpec, TensorSpec, export_graph
from rtvla_edge.exporters.passes import fuse_patch_rope

EGO = "ego frame: x forward, y right, origin at the ego vehicle (SimLingo convention)"


class DrivingGraph(nn.Module):
    def __init__(self, student):
        super().__init__()
        self.student = student

    def forward(self, image, speed, target_points):
        out = self.student(image, speed, target_points)
        return out["path"], out["speed_waypoints"], out["visual_tokens"]


class ResamplerGraph(nn.Module):
    def __init__(self, student):
        super().__init__()
        self.resampler = student.resampler

    def forward(self, visual_tokens):
        return self.resampler(visual_tokens)


def driving_spec(cfg: StudentConfig) -> GraphSpec:
    h, w = cfg.preprocess.resize_hw
    gh, gw = cfg.grid_hw
    return GraphSpec("driving", "driving.onnx", inputs=[
        TensorSpec("image", "uint8", ("batch", h, w, 3), frame="camera",
                   description="front camera, RGB, bonnet-cropped and resized as manifest.preprocess says"),
        TensorSpec("speed", "float32", ("batch", 1), unit="m/s", description="ego speed, >= 0"),
        TensorSpec("target_points", "float32", ("batch", 2, 2), unit="m", frame=EGO,
                   description="the next two route target points"),
    ], outputs=[
        TensorSpec("path", "float32", ("batch", cfg.driving.num_path, 2), unit="m", frame=EGO,
                   description="geometric path waypoints, 1 m apart"),
        TensorSpec("speed_waypoints", "float32", ("batch", cfg.driving.num_speed, 2), unit="m", frame=EGO,
                   description="future ego positions every 0.25 s (temporal waypoints)"),
        TensorSpec("visual_tokens", "float32", ("batch", gh * gw, cfg.vision.width),
                   description="V^S: EVA-02 patch tokens, the language branch's input"),
    ])


def resampler_spec(cfg: StudentConfig) -> GraphSpec:
    gh, gw = cfg.grid_hw
    return GraphSpec("resampler", "resampler.onnx", inputs=[
        TensorSpec("visual_tokens", "float32", ("batch", gh * gw, cfg.vision.width)),
    ], outputs=[
        TensorSpec("latents", "float32", ("batch", cfg.resampler.num_latents, cfg.decoder.transformer.hidden),
                   description="a^k: the decoder's prefix embeddings"),
    ])


def export_student(student, directory: Path, opset: int, metadata_props: dict[str, str], progress,
                   fuse_rope: bool = False, kept_ids: tuple[int, ...] | None = None) -> list[GraphSpec]:
    """Write the three student graphs into `directory`; returns their specs (for the manifest).

    fuse_rope: rewrite the driving graph's EVA-02 RoPE into onnxruntime's contrib RotaryEmbedding
    (measured -7% per frame on rtvla-small on this CPU); off by default because the graph then needs
    a runtime with onnxruntime's contrib ops (onnxruntime, OpenVINO). kept_ids: a pruned vocabulary's
    ids (`rtvla_edge.vocab`): the decoder keeps only those rows of its tables and its logits cover
    only them.
    """
    cfg: StudentConfig = student.cfg
    example = student.example_inputs(batch=2)
    specs = []
    for module, spec, args in (
        (DrivingGraph(student), driving_spec(cfg), (example["image"], example["speed"], example["target_points"])),
        (ResamplerGraph(student), resampler_spec(cfg), (torch.randn(2, *driving_spec(cfg).outputs[2].shape[1:]),)),
        (DecoderGraph(student.decoder, with_hidden=False, kept_ids=kept_ids),
         decoder_spec(cfg.decoder, with_hidden=False, kept=None if kept_ids is None else len(kept_ids)),
         decoder_example(cfg.decoder, id_range=None if kept_ids is None else len(kept_ids))),
    ):
        progress(f"export {spec.file}")
        passes = (fuse_patch_rope,) if fuse_rope and spec.name == "driving" else ()
        export_graph(module, args, [t.name for t in spec.inputs], spec, directory, opset,
                     {**metadata_props, "rtvla_edge.graph": spec.name}, passes=passes)
        specs.append(spec)
    if kept_ids is not None:
        check_pruned_head(directory / "decoder.onnx", len(kept_ids), cfg.decoder.transformer.hidden,
                          cfg.decoder.vocab_size)
    return specs


def check_pruned_head(path: Path, kept: int, hidden: int, vocab_size: int) -> None:
    """The exported decoder's head and its token lookup must read (kept, hidden) tables and no
    full-vocabulary table may remain: what the bundle's size and per-token speed rest on."""
    import onnx

    model = onnx.load(path, load_external_data=False)
    _, weight = lm_head(model)
    dims = {init.name: tuple(init.dims) for init in model.graph.initializer}
    lookups = sorted({n.input[0] for n in model.graph.node if n.op_type == "Gather" and "input_ids" in n.input})
    wrong = {name: dims.get(name) for name in [weight, *lookups] if dims.get(name) != (kept, hidden)}
    full = [name for name, shape in dims.items() if shape and shape[0] == vocab_size]
    if wrong or full:
        raise ExportError(f"{path.name}: expected the LM head and token lookup over ({kept}, {hidden}) tables and no "
                          f"{vocab_size}-row table, found {wrong or {name: dims[name] for name in full}}")
