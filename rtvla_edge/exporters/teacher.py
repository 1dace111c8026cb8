"""SimLingo's three graphs: the prefix (vision and prompt ids), one KV-cached Qwen2, the waypoint heads.

    prefix.onnx          image, speed, target_points
                         -> prefix_embeds, commentary_ids, driving_ids, query_embeds
    decoder.onnx         the shared KV decoder (`rtvla_edge.exporters.decoder`) with `hidden_states`
    waypoint_heads.onnx  query_hidden_states -> path, speed_waypoints

The runtime chains them (`rtvla_edge.runtime.teacher`); the decoder puts inputs_embeds before
input_ids, so text followed by queries takes two calls over one cache:

    vision only : decoder(prefix_embeds, driving_ids, past 0) -> decoder(query_embeds, no ids, past)
                  -> hidden_states -> waypoint_heads
    commentary  : decoder(prefix_embeds, commentary_ids, past 0), then one id per step against the
                  cache (KV-cached) or the whole sequence again at every step (SimLingo as shipped);
                  then " Waypoints:" ids and the queries as above

The prefix graph also returns the 30 learned query embeddings, batched: everything the decoder is
fed comes from one graph, and no zero-input graph is needed to hold a constant.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from rtvla_edge.core.config import TeacherConfig
from rtvla_edge.exporters.decoder import DecoderGraph, decoder_example, decoder_spec
from rtvla_edge.exporters.fused_decoder import fuse_spec, fused_decoder_graph, unfusable_reason
from rtvla_edge.exporters.manifest import MAX_POSITIONS
from rtvla_edge.exporters import onnx_graph
from rtvla_edge.exporters.onnx_graph import GraphSpec, TensorSpec, save_graph
from rtvla_edge.exporters.side_by_side import ForkedExport, export_jobs
from rtvla_edge.exporters.student import EGO
from rtvla_edge.models.teacher import (
    DIGIT_IDS,
    DOT_ID,
    DRIVING_PROMPT_IDS,
    SPEED_PREFIX_IDS,
    SPEED_SUFFIX_IDS,
    WAYPOINTS_IDS,
)

# The graph spells speeds with at most two integer digits: up to 99.9 m/s (360 km/h).
SPEED_INTEGER_DIGITS = 2


def graph_speed_text_ids(speed: torch.Tensor) -> torch.Tensor:
    """`models.teacher.speed_text_ids` in tensor arithmetic that torch.export traces.

    Both integer digits are computed; the leading one is dropped when no sample of the batch needs
    it, as `speed_text_ids` pads only to what the fastest sample needs. So the length (10 or 11
    ids) depends on the data and is a symbolic dim of the graph; a fixed "05.3" would be a prompt
    SimLingo never sees. A speed that rounds to 100.0 m/s or more would lose its hundreds digit
    and a negative one has no text; a graph cannot raise, so the runtime checks every speed
    against the digits the manifest records before it runs the graph
    (`rtvla_edge.runtime.teacher.check_speed`).
    """
    tenths = torch.round(speed.reshape(-1).double() * 10).long()  # (B,) as speed_text_ids rounds
    powers = 10 ** torch.arange(SPEED_INTEGER_DIGITS, -1, -1)  # tens, units, tenths of a m/s
    digit_ids = torch.tensor(DIGIT_IDS)[(tenths[:, None] // powers) % 10]  # (B, 3)
    unneeded = (tenths.max() < 10 ** SPEED_INTEGER_DIGITS).long().item()  # leading digit is 0 for all
    torch._check(unneeded >= 0)
    torch._check(unneeded <= 1)
    batch = tenths.shape[0]
    return torch.cat([_rows(SPEED_PREFIX_IDS, batch), digit_ids[:, unneeded:SPEED_INTEGER_DIGITS],
                      _rows((DOT_ID,), batch), digit_ids[:, SPEED_INTEGER_DIGITS:], _rows(SPEED_SUFFIX_IDS, batch)],
                     dim=1)  # (B, 10 | 11)


def _rows(ids: tuple[int, ...], batch) -> torch.Tensor:
    return torch.tensor(ids).expand(batch, len(ids))  # (B, len(ids))


class PrefixGraph(nn.Module):
    def __init__(self, teacher):
        super().__init__()
        self.teacher = teacher

    def forward(self, image, speed, target_points):
        speed_ids = graph_speed_text_ids(speed)
        batch = speed_ids.shape[0]
        commentary_prompt = self.teacher.cfg.language.prompt_ids
        return (
            self.teacher.prefix_embeds(image, target_points),
            torch.cat([speed_ids, _rows(commentary_prompt, batch)], dim=1),
            torch.cat([speed_ids, _rows(DRIVING_PROMPT_IDS, batch)], dim=1),
            self.teacher.query_embeds(image.shape[0]),
        )


class WaypointHeadsGraph(nn.Module):
    def __init__(self, teacher):
        super().__init__()
        self.teacher = teacher

    def forward(self, query_hidden_states):
        out = self.teacher.waypoints(query_hidden_states)
        return out["path"], out["speed_waypoints"]


def prefix_spec(cfg: TeacherConfig) -> GraphSpec:
    h, w = cfg.preprocess.resize_hw
    hidden = cfg.llm.transformer.hidden
    tokens_per_tile = (cfg.vision.image_size // cfg.vision.patch_size * cfg.downsample_ratio) ** 2
    prefix_length = cfg.num_tiles * int(tokens_per_tile) + 2
    return GraphSpec("prefix", "prefix.onnx", inputs=[
        TensorSpec("image", "uint8", ("batch", h, w, 3), frame="camera",
                   description="front camera, RGB, bonnet-cropped and resized as manifest.preprocess says; "
                               f"cut into {cfg.num_tiles} tiles left to right"),
        TensorSpec("speed", "float32", ("batch", 1), unit="m/s",
                   description=f"ego speed, >= 0 and rounding to at most {10 ** SPEED_INTEGER_DIGITS - 0.1:.1f}"),
        TensorSpec("target_points", "float32", ("batch", 2, 2), unit="m", frame=EGO,
                   description="the next two route target points"),
    ], outputs=[
        TensorSpec("prefix_embeds", "float32", ("batch", prefix_length, hidden),
                   description="[image embeds; 2 target-point tokens]: the decoder's inputs_embeds at prefill"),
        TensorSpec("commentary_ids", "int64", ("batch", "commentary_length"),
                   description='"Current speed: X.Y m/s." + the commentary prompt (chat template)'),
        TensorSpec("driving_ids", "int64", ("batch", "driving_length"),
                   description='"Current speed: X.Y m/s." + "Predict the waypoints." (chat template)'),
        TensorSpec("query_embeds", "float32", ("batch", cfg.num_path + cfg.num_speed, hidden),
                   description="the learned path then speed queries, fed after the text"),
    ], metadata={
        # The runtime refuses speeds the graph cannot spell (see graph_speed_text_ids).
        "speed_text": {"integer_digits": SPEED_INTEGER_DIGITS, "decimals": 1, "rounding": "half to even",
                       "leading_zero": "only when another sample of the batch needs two digits"},
    })


def waypoint_heads_spec(cfg: TeacherConfig) -> GraphSpec:
    hidden = cfg.llm.transformer.hidden
    return GraphSpec("waypoint_heads", "waypoint_heads.onnx", inputs=[
        TensorSpec("query_hidden_states", "float32", ("batch", cfg.num_path + cfg.num_speed, hidden),
                   description="the decoder's hidden_states at the query positions, path queries first"),
    ], outputs=[
        TensorSpec("path", "float32", ("batch", cfg.num_path, 2), unit="m", frame=EGO,
                   description="geometric path waypoints, 1 m apart"),
        TensorSpec("speed_waypoints", "float32", ("batch", cfg.num_speed, 2), unit="m", frame=EGO,
                   description="future ego positions every 0.25 s (temporal waypoints)"),
    ], metadata={
        # SimLingo answers "{commentary} Waypoints:" before its queries.
        "after_commentary_ids": list(WAYPOINTS_IDS),
        "num_path": cfg.num_path, "num_speed": cfg.num_speed,
    })


def export_teacher(teacher, directory: Path, opset: int, metadata_props: dict[str, str], progress) -> list[GraphSpec]:
    """Write the three teacher graphs into `directory`; returns their specs (for the manifest).

    The prefix and heads graphs are exported in a forked child while this process writes the
    decoder (`exporters.side_by_side`). The decoder is Qwen2, the student decoder's family, so it is
    built from its weights in onnxruntime's fused ops (`exporters.fused_decoder`), not traced:
    SimLingo's 0.5B decoder took 98.9 s to trace (and 15.2 s to save and check) on this project's
    AVX-512 EPYC, 1.9 s to build with its weights streamed to the data file
    (benchmarks/results/teacher_export-vnni.txt). A decoder GroupQueryAttention cannot run (a head
    size not a multiple of 16) is traced, and the manifest says which it is.
    """
    cfg: TeacherConfig = teacher.cfg
    example = teacher.example_inputs(batch=2)
    queries = torch.randn(2, teacher.num_queries, cfg.llm.transformer.hidden, generator=torch.Generator().manual_seed(0))
    prefix = (PrefixGraph(teacher), prefix_spec(cfg), (example["image"], example["speed"], example["target_points"]))
    heads = (WaypointHeadsGraph(teacher), waypoint_heads_spec(cfg), (queries,))
    decoder = decoder_spec(cfg.llm, with_hidden=True)
    progress(f"export {prefix[1].file} and {heads[1].file} (a child process) beside {decoder.file}")
    child = ForkedExport([prefix, heads], directory, opset, metadata_props)
    try:
        write_decoder(teacher.llm, decoder, directory, opset, metadata_props)
        progress(f"{decoder.file} done; waiting for {prefix[1].file} and {heads[1].file}")
        child.join()
    finally:
        child.kill()
    return [prefix[1], decoder, heads[1]]


def write_decoder(llm, spec: GraphSpec, directory: Path, opset: int, metadata_props: dict[str, str]) -> None:
    """The teacher's decoder graph: built fused where GroupQueryAttention takes it, else traced;
    `spec` records which (its `attention`, and the narrower attention_mask a fused graph takes)."""
    props = {**metadata_props, "rtvla_edge.graph": spec.name}
    why_not = unfusable_reason(llm.cfg.transformer)
    if why_not is None:
        # Weights too big for one protobuf go straight to the data file as they are built.
        weight_bytes = sum(p.numel() * p.element_size() for p in llm.parameters())
        data = directory / f"{spec.file}.data" if weight_bytes > onnx_graph.EXTERNAL_DATA_THRESHOLD else None
        model = fused_decoder_graph(llm, max_positions=MAX_POSITIONS, opset=opset, with_hidden=True,
                                    external_data=data)
        fuse_spec(spec)
        save_graph(model, spec, directory, props, checked=False)  # onnx has no contrib ops: parity proves it
        return
    spec.metadata["attention_why_traced"] = why_not
    export_jobs([(DecoderGraph(llm, with_hidden=True), spec, decoder_example(llm.cfg))], directory, opset,
                metadata_props)
