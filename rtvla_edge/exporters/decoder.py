"""One KV-cached decoder graph, shared by the student's language decoder and the teacher's Qwen2.

    decoder.onnx  input_ids, inputs_embeds, attention_mask, position_ids, past_key_values.{i}.key|value
                  -> logits (last position only), present.{i}.key|value[, hidden_states]

The new positions are [inputs_embeds; embed(input_ids)], after the past; either part may have
length 0. One graph serves prefill (past length 0, a prefix and prompt ids) and decode steps (one
id against the previous present) with the same weights, stored once. `hidden_states` (with_hidden)
are the final-norm states of every new position: the teacher's waypoint heads read its queries'.
"""

from __future__ import annotations

import torch
from torch import nn

from rtvla_edge.config import DecoderConfig
from rtvla_edge.exporters.onnx_graph import GraphSpec, TensorSpec


class DecoderGraph(nn.Module):
    """Flat tensors in and out: ONNX has no cache objects."""

    def __init__(self, decoder, with_hidden: bool):
        super().__init__()
        self.decoder = decoder
        self.with_hidden = with_hidden
        self.layers = decoder.cfg.transformer.layers

    def forward(self, input_ids, inputs_embeds, attention_mask, position_ids, *past):
        past_key_values = [(past[2 * i], past[2 * i + 1]) for i in range(self.layers)]
        x = torch.cat([inputs_embeds, self.decoder.embed_tokens(input_ids)], dim=1)  # (B, T_pre + T_ids, D)
        hidden, presents = self.decoder.hidden_states(x, attention_mask, position_ids, past_key_values)
        # The last position only: a prefill of hundreds of tokens yields one vocabulary-wide row.
        logits = self.decoder.logits(hidden[:, -1:])  # (B, 1, V)
        outputs = (logits,) + tuple(t for kv in presents for t in kv)
        return outputs + ((hidden,) if self.with_hidden else ())


def decoder_spec(decoder_cfg: DecoderConfig, with_hidden: bool) -> GraphSpec:
    t = decoder_cfg.transformer
    kv = ("batch", t.kv_heads, "past_sequence_length", t.head_dim)
    present = ("batch", t.kv_heads, "total_sequence_length", t.head_dim)
    inputs = [
        TensorSpec("input_ids", "int64", ("batch", "sequence_length"),
                   description="new token ids, after inputs_embeds; length 0 allowed"),
        TensorSpec("inputs_embeds", "float32", ("batch", "prefix_length", t.hidden),
                   description="embeddings placed before input_ids (the prefix at prefill, length 0 at a decode step)"),
        TensorSpec("attention_mask", "int64", ("batch", "total_sequence_length"),
                   description="1 for every past and new position to attend to"),
        TensorSpec("position_ids", "int64", ("batch", "query_length"),
                   description="positions of [inputs_embeds; input_ids]: past length + 0, 1, ..."),
    ]
    outputs = [TensorSpec("logits", "float32", ("batch", 1, decoder_cfg.vocab_size),
                          description="next-token logits of the last position only")]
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
        "hidden": t.hidden, "vocab_size": decoder_cfg.vocab_size,
    })


def decoder_example(decoder_cfg: DecoderConfig, batch: int = 2, ids: int = 3, prefix: int = 2, past: int = 4) -> tuple:
    """Trace-time decoder inputs. Every dynamic dim is traced at >= 2: torch.export specialises a
    dim it sees at 0 or 1, which would freeze prefill-only or decode-only behaviour into the graph
    (or make a length-0 input_ids or prefix fail at run time)."""
    t = decoder_cfg.transformer
    gen = torch.Generator().manual_seed(0)
    total = past + prefix + ids
    return (
        torch.randint(0, decoder_cfg.vocab_size, (batch, ids), generator=gen),
        torch.randn(batch, prefix, t.hidden, generator=gen),
        torch.ones(batch, total, dtype=torch.int64),
        torch.arange(past, total).expand(batch, -1).contiguous(),
    ) + tuple(torch.randn(batch, t.kv_heads, past, t.head_dim, generator=gen) for _ in range(2 * t.layers))
