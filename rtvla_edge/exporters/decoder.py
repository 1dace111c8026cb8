"""One KV-cached decoder graph, shared by the student's language decoder and the teacher's Qwen2.

    decoder.onnx  input_ids, inputs_embeds, attention_mask, position_ids, past_key_values.{i}.key|value
                  -> logits (last position only), present.{i}.key|value[, hidden_states]

The new positions are [inputs_embeds; embed(input_ids)], after the past; either part may have
length 0. One graph serves prefill (past length 0, a prefix and prompt ids) and decode steps (one
id against the previous present) with the same weights, stored once. `hidden_states` (with_hidden)
are the final-norm states of every new position: the teacher's waypoint heads read its queries'.

A pruned vocabulary (`kept_ids`, K sorted ids) keeps rows `kept_ids` of the tables and nothing
else: the LM head is the same Gemm(transB=1) over a (K, D) initializer (the form a 4-bit
MatMulNBits pass quantizes like the full head), logits are (B, 1, K), and `input_ids` are
positions in `kept_ids`. With tied embeddings the one (K, D) table serves both the lookup and the
head, so the full 151,655-row table leaves the bundle; the inputs a decoder ever reads (its prompt
and its own outputs) are kept ids by the vocabulary's contract, and the runner maps ids to positions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rtvla_edge.core.config import DecoderConfig
from rtvla_edge.core.errors import ExportError
from rtvla_edge.exporters.onnx_graph import GraphSpec, TensorSpec
from rtvla_edge.models.decoder import head_logits


class DecoderGraph(nn.Module):
    """Flat tensors in and out: ONNX has no cache objects."""

    def __init__(self, decoder, with_hidden: bool, kept_ids: tuple[int, ...] | None = None):
        super().__init__()
        self.decoder = decoder
        self.with_hidden = with_hidden
        self.layers = decoder.cfg.transformer.layers
        self.pruned = kept_ids is not None
        if self.pruned:
            rows = torch.tensor(kept_ids, dtype=torch.int64)
            self.kept_embed = nn.Parameter(decoder.embed_tokens.weight.detach()[rows].clone(), requires_grad=False)
            tied = decoder.lm_head is None
            self.kept_head = self.kept_embed if tied else nn.Parameter(
                decoder.head_weight.detach()[rows].clone(), requires_grad=False)

    def forward(self, input_ids, inputs_embeds, attention_mask, position_ids, *past):
        past_key_values = [(past[2 * i], past[2 * i + 1]) for i in range(self.layers)]
        embed = F.embedding(input_ids, self.kept_embed) if self.pruned else self.decoder.embed_tokens(input_ids)
        x = torch.cat([inputs_embeds, embed], dim=1)  # (B, T_pre + T_ids, D)
        hidden, presents = self.decoder.hidden_states(x, attention_mask, position_ids, past_key_values)
        # The last position only: a prefill of hundreds of tokens yields one vocabulary-wide row.
        last = hidden[:, -1:]
        logits = head_logits(last, self.kept_head) if self.pruned else self.decoder.logits(last)  # (B, 1, V or K)
        outputs = (logits,) + tuple(t for kv in presents for t in kv)
        return outputs + ((hidden,) if self.with_hidden else ())


def decoder_spec(decoder_cfg: DecoderConfig, with_hidden: bool, kept: int | None = None) -> GraphSpec:
    """kept: the size of a pruned vocabulary (None: the full one)."""
    t = decoder_cfg.transformer
    ids = ("new token ids" if kept is None else
           "new tokens as positions in the bundle's vocabulary (id = vocab ids[position])")
    width = decoder_cfg.vocab_size if kept is None else kept
    kv = ("batch", t.kv_heads, "past_sequence_length", t.head_dim)
    present = ("batch", t.kv_heads, "total_sequence_length", t.head_dim)
    inputs = [
        TensorSpec("input_ids", "int64", ("batch", "sequence_length"),
                   description=f"{ids}, after inputs_embeds; length 0 allowed"),
        TensorSpec("inputs_embeds", "float32", ("batch", "prefix_length", t.hidden),
                   description="embeddings placed before input_ids (the prefix at prefill, length 0 at a decode step)"),
        TensorSpec("attention_mask", "int64", ("batch", "total_sequence_length"),
                   description="1 for every past and new position to attend to"),
        TensorSpec("position_ids", "int64", ("batch", "query_length"),
                   description="positions of [inputs_embeds; input_ids]: past length + 0, 1, ..."),
    ]
    outputs = [TensorSpec("logits", "float32", ("batch", 1, width),
                          description="next-token logits of the last position only"
                                      + ("" if kept is None else ", over the vocabulary's kept ids in order"))]
    for i in range(t.layers):
        inputs += [TensorSpec(f"past_key_values.{i}.key", "float32", kv),
                   TensorSpec(f"past_key_values.{i}.value", "float32", kv)]
        outputs += [TensorSpec(f"present.{i}.key", "float32", present),
                    TensorSpec(f"present.{i}.value", "float32", present)]
    if with_hidden:
        outputs.append(TensorSpec("hidden_states", "float32", ("batch", "query_length", t.hidden),
                                  description="final-norm hidden states of every new position"))
    return GraphSpec("decoder", "decoder.onnx", inputs, outputs, metadata={
        "num_layers": t.layers, "num_kv_heads": t.kv_heads, "head_dim": t.head_dim,
        "hidden": t.hidden, "vocab_size": decoder_cfg.vocab_size, "logits_size": width,
    })


def decoder_example(decoder_cfg: DecoderConfig, batch: int = 2, ids: int = 3, prefix: int = 2, past: int = 4,
                    id_range: int | None = None) -> tuple:
    """Trace-time decoder inputs. Every dynamic dim is traced at >= 2: torch.export specialises a
    dim it sees at 0 or 1, which would freeze prefill-only or decode-only behaviour into the graph
    (or make a length-0 input_ids or prefix fail at run time)."""
    t = decoder_cfg.transformer
    gen = torch.Generator().manual_seed(0)
    total = past + prefix + ids
    return (
        torch.randint(0, id_range or decoder_cfg.vocab_size, (batch, ids), generator=gen),
        torch.randn(batch, prefix, t.hidden, generator=gen),
        torch.ones(batch, total, dtype=torch.int64),
        torch.arange(past, total).expand(batch, -1).contiguous(),
    ) + tuple(torch.randn(batch, t.kv_heads, past, t.head_dim, generator=gen) for _ in range(2 * t.layers))


def lm_head(model) -> tuple[object, str]:
    """The LM head of an exported decoder (an onnx.ModelProto): (its Gemm or MatMul node, the name of
    its weight initializer). The same walk finds the full head (V, D) and a pruned one (K, D), so a
    graph pass (quantization) treats both alike: back from the `logits` output through reshapes."""
    producer = {out: node for node in model.graph.node for out in node.output}
    initializers = {init.name for init in model.graph.initializer}
    node = producer["logits"]
    while node.op_type in ("Reshape", "Squeeze", "Unsqueeze", "Identity"):
        node = producer[node.input[0]]
    weight = next((name for name in node.input[1:2] if name in initializers), None)
    if node.op_type not in ("Gemm", "MatMul", "MatMulNBits") or weight is None:
        raise ExportError(f"decoder graph: expected the logits to come from a Gemm/MatMul over an initializer, "
                         f"found {node.op_type}({', '.join(node.input)})")
    return node, weight
