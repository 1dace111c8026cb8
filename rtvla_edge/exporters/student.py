"""The student's three graphs: driving (real-time), resampler, and one KV-cached decoder.

    driving.onnx    image, speed, target_points -> path, speed_waypoints, visual_tokens
    resampler.onnx  visual_tokens -> latents (the decoder's prefix embeddings)
    decoder.onnx    input_ids, inputs_embeds, attention_mask, position_ids, past_key_values.{i}.key|value
                    -> logits (last position only), present.{i}.key|value

The decoder serves prefill (past length 0, prefix = latents, ids = prompt) and decode steps
(prefix length 0, one id, the previous present as past) with the same weights, stored once.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from rtvla_edge.config import StudentConfig
from rtvla_edge.exporters.onnx_graph import GraphSpec, TensorSpec, export_graph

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


class DecoderGraph(nn.Module):
    """Flat tensors in and out: ONNX has no cache objects."""

    def __init__(self, decoder):
        super().__init__()
        self.decoder = decoder
        self.layers = decoder.cfg.transformer.layers

    def forward(self, input_ids, inputs_embeds, attention_mask, position_ids, *past):
        past_key_values = [(past[2 * i], past[2 * i + 1]) for i in range(self.layers)]
        logits, presents = self.decoder(input_ids, inputs_embeds, attention_mask, position_ids,
                                        past_key_values, last_only=True)
        return (logits,) + tuple(t for kv in presents for t in kv)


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


def decoder_spec(cfg: StudentConfig) -> GraphSpec:
    t = cfg.decoder.transformer
    kv = ("batch", t.kv_heads, "past_sequence_length", t.head_dim)
    present = ("batch", t.kv_heads, "total_sequence_length", t.head_dim)
    inputs = [
        TensorSpec("input_ids", "int64", ("batch", "sequence_length"), description="new token ids"),
        TensorSpec("inputs_embeds", "float32", ("batch", "prefix_length", t.hidden),
                   description="embeddings placed before input_ids (resampler latents at prefill, length 0 after)"),
        TensorSpec("attention_mask", "int64", ("batch", "total_sequence_length"),
                   description="1 for every past and new position to attend to"),
        TensorSpec("position_ids", "int64", ("batch", "query_length"),
                   description="positions of [inputs_embeds; input_ids]: past length + 0, 1, ..."),
    ]
    outputs = [TensorSpec("logits", "float32", ("batch", 1, cfg.decoder.vocab_size),
                          description="next-token logits of the last position only")]
    for i in range(t.layers):
        inputs += [TensorSpec(f"past_key_values.{i}.key", "float32", kv),
                   TensorSpec(f"past_key_values.{i}.value", "float32", kv)]
        outputs += [TensorSpec(f"present.{i}.key", "float32", present),
                    TensorSpec(f"present.{i}.value", "float32", present)]
    return GraphSpec("decoder", "decoder.onnx", inputs, outputs, metadata={
        "num_layers": t.layers, "num_kv_heads": t.kv_heads, "head_dim": t.head_dim,
        "hidden": t.hidden, "vocab_size": cfg.decoder.vocab_size,
    })


def decoder_example(cfg: StudentConfig, batch: int = 2, ids: int = 3, prefix: int = 2, past: int = 4) -> tuple:
    """Trace-time decoder inputs. Every dynamic dim is traced at >= 2: torch.export specialises a
    dim it sees at 0 or 1, which would freeze prefill-only or decode-only behaviour into the graph."""
    t = cfg.decoder.transformer
    gen = torch.Generator().manual_seed(0)
    total = past + prefix + ids
    return (
        torch.randint(0, cfg.decoder.vocab_size, (batch, ids), generator=gen),
        torch.randn(batch, prefix, t.hidden, generator=gen),
        torch.ones(batch, total, dtype=torch.int64),
        torch.arange(past, total).expand(batch, -1).contiguous(),
    ) + tuple(torch.randn(batch, t.kv_heads, past, t.head_dim, generator=gen) for _ in range(2 * t.layers))


def export_student(student, directory: Path, opset: int, metadata_props: dict[str, str], progress) -> list[GraphSpec]:
    """Write the three student graphs into `directory`; returns their specs (for the manifest)."""
    cfg: StudentConfig = student.cfg
    example = student.example_inputs(batch=2)
    specs = []
    for module, spec, args in (
        (DrivingGraph(student), driving_spec(cfg), (example["image"], example["speed"], example["target_points"])),
        (ResamplerGraph(student), resampler_spec(cfg), (torch.randn(2, *driving_spec(cfg).outputs[2].shape[1:]),)),
        (DecoderGraph(student.decoder), decoder_spec(cfg), decoder_example(cfg)),
    ):
        progress(f"export {spec.file}")
        export_graph(module, args, [t.name for t in spec.inputs], spec, directory, opset,
                     {**metadata_props, "rtvla_edge.graph": spec.name})
        specs.append(spec)
    return specs
