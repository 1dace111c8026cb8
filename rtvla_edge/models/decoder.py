"""A Qwen2-style causal decoder with explicit KV tensors, and greedy generation over it.

The same class is the student's compact language decoder and the teacher's Qwen2-0.5B. One forward
serves prefill (no past) and decode steps (a past per layer): that is the graph the bundle exports.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from rtvla_edge.core.config import DecoderConfig
from rtvla_edge.core.tokens import before_stop
from rtvla_edge.models.layers import TransformerStack

KV = list[tuple[torch.Tensor, torch.Tensor]]


def head_logits(hidden: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """(..., D) hidden states x a (V, D) table -> (..., V) logits.

    Through a 2-D linear so the ONNX graph holds Gemm(transB=1) reading the table as stored; a
    3-D linear exports as MatMul(Transpose(W)), which onnxruntime folds into a second, transposed
    151,655-row copy of the table at load time.
    """
    flat = F.linear(hidden.reshape(-1, hidden.shape[-1]), weight)  # (B*T, V)
    return flat.view(*hidden.shape[:-1], weight.shape[0])


class Decoder(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.cfg = cfg
        hidden = cfg.transformer.hidden
        self.embed_tokens = nn.Embedding(cfg.vocab_size, hidden)
        self.stack = TransformerStack(cfg.transformer)
        self.lm_head = None if cfg.tie_embeddings else nn.Linear(hidden, cfg.vocab_size, bias=False)

    @property
    def head_weight(self) -> torch.Tensor:
        """The (V, D) output table: the token embeddings when tied."""
        return self.embed_tokens.weight if self.lm_head is None else self.lm_head.weight

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return head_logits(hidden, self.head_weight)

    def hidden_states(self, x, attention_mask=None, position_ids=None, past_key_values: KV | None = None):
        """Run the block stack on embeddings x (B, T, D); masks and positions default to a dense causal run."""
        b, t, _ = x.shape
        past = 0 if past_key_values is None else past_key_values[0][0].shape[2]
        if attention_mask is None:
            attention_mask = torch.ones(b, past + t, dtype=torch.int64, device=x.device)
        if position_ids is None:
            position_ids = torch.arange(past, past + t, device=x.device).expand(b, t)
        return self.stack(x, attention_mask, position_ids, past_key_values)

    def forward(self, input_ids, inputs_embeds=None, attention_mask=None, position_ids=None,
                past_key_values: KV | None = None, last_only: bool = True):
        """Logits of [inputs_embeds; embed(input_ids)] and the new per-layer KV.

        `last_only` keeps the deployed contract: a prefill of hundreds of tokens yields one
        151,655-wide row, not hundreds.
        """
        x = self.embed_tokens(input_ids)  # (B, T_ids, D)
        if inputs_embeds is not None:
            x = torch.cat([inputs_embeds, x], dim=1)  # (B, T_pre + T_ids, D)
        hidden, presents = self.hidden_states(x, attention_mask, position_ids, past_key_values)
        if last_only:
            hidden = hidden[:, -1:]
        return self.logits(hidden), presents


@dataclass
class Generation:
    tokens: torch.Tensor  # (B, steps) greedy ids; after a sample stops, its stop id repeats
    step_logits: torch.Tensor | None  # (B, steps, V) logits that chose each token, when asked for
    past_key_values: KV | None  # cache covering prefix + prompt + tokens[:, :-1] (use_cache only)
    stop_ids: tuple[int, ...]

    def sequences(self) -> list[list[int]]:
        """Per sample, the ids before the first stop token."""
        return before_stop(self.tokens.tolist(), self.stop_ids)


@torch.no_grad()
def greedy_generate(decoder: Decoder, prefix_embeds: torch.Tensor | None, prompt_ids: torch.Tensor,
                    max_new_tokens: int, stop_ids=(), use_cache: bool = True,
                    return_logits: bool = False, keep_ids: torch.Tensor | None = None) -> Generation:
    """Greedy decoding of `max_new_tokens` after [prefix_embeds; prompt_ids], stopping early when
    every sample has produced a stop id.

    use_cache=False re-runs the whole sequence at every step (SimLingo as shipped); use_cache=True
    prefills once and then feeds one token per step against explicit KV tensors.
    keep_ids (K,) sorted int64: the argmax runs over these ids only (a pruned vocabulary's
    contract, computed from the full head); `step_logits` stay full-width, so a caller can see
    where the unrestricted argmax would have gone.
    """
    stop_ids = tuple(stop_ids)
    batch = prompt_ids.shape[0]
    ids = prompt_ids
    past: KV | None = None
    tokens, logits_seen = [], []
    done = torch.zeros(batch, dtype=torch.bool, device=prompt_ids.device)
    stop_tensor = torch.tensor(stop_ids, dtype=torch.int64, device=prompt_ids.device)
    for step in range(max_new_tokens):
        if not use_cache:
            logits, _ = decoder(ids, prefix_embeds)
        elif past is None:
            logits, past = decoder(prompt_ids, prefix_embeds)
        else:
            logits, past = decoder(tokens[-1], past_key_values=past)
        logits = logits[:, -1]  # (B, V)
        if keep_ids is None:
            next_token = logits.argmax(dim=-1)
        else:
            next_token = keep_ids[logits[:, keep_ids].argmax(dim=-1)]
        if stop_ids:
            # A finished sample keeps emitting its stop id so the batch stays rectangular.
            next_token = torch.where(done, torch.full_like(next_token, stop_ids[0]), next_token)
            done = done | torch.isin(next_token, stop_tensor)
        tokens.append(next_token[:, None])
        if return_logits:
            logits_seen.append(logits)
        ids = torch.cat([ids, next_token[:, None]], dim=1)
        if stop_ids and bool(done.all()):
            break
    return Generation(
        tokens=torch.cat(tokens, dim=1) if tokens else prompt_ids.new_zeros(batch, 0),
        step_logits=torch.stack(logits_seen, dim=1) if return_logits and logits_seen else None,
        past_key_values=past,
        stop_ids=stop_ids,
    )
