"""The language runner: resampler + one KV-cached decoder graph, greedy decoding (torch-free).

    prefill:  inputs_embeds = latents a^k, input_ids = prompt, past length 0   -> logits, present
    step t:   inputs_embeds length 0, input_ids = [token t-1], past = present  -> logits, present

The prefix is never recomputed: each step feeds one id against the previous step's KV tensors.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from rtvla_edge.runtime.manifest import Bundle
from rtvla_edge.runtime.session import SessionConfig, SessionStatus, open_session


@dataclass
class Commentary:
    tokens: np.ndarray  # (B, steps) int64 greedy ids; after a sample stops its stop id repeats
    stop_ids: tuple[int, ...]
    prefill_ms: float
    token_ms: list[float]  # one per decode step after the prefill
    step_logits: np.ndarray | None = None  # (B, steps, V) when asked for
    texts: list[str] = field(default_factory=list)

    def sequences(self) -> list[list[int]]:
        """Per sample, the ids before the first stop token."""
        out = []
        for row in self.tokens.tolist():
            cut = next((i for i, t in enumerate(row) if t in self.stop_ids), len(row))
            out.append(row[:cut])
        return out


class LanguageRunner:
    def __init__(self, bundle: Bundle, session_config: SessionConfig = SessionConfig()):
        self.bundle = bundle
        self.resampler, status_r = open_session(bundle.path("resampler"), session_config)
        self.decoder, status_d = open_session(bundle.path("decoder"), session_config)
        self.status: tuple[SessionStatus, ...] = (status_r, status_d)
        meta = bundle.manifest["graphs"]["decoder"]
        self.layers, self.kv_heads = meta["num_layers"], meta["num_kv_heads"]
        self.head_dim, self.hidden = meta["head_dim"], meta["hidden"]
        self.prompt_ids = np.asarray(bundle.language["prompt_ids"], dtype=np.int64)
        self.stop_ids = tuple(bundle.language["stop_ids"])
        self.max_new_tokens = int(bundle.language["max_new_tokens"])
        self.output_names = [o.name for o in self.decoder.get_outputs()]
        self._tokenizer = None

    def latents(self, visual_tokens: np.ndarray) -> np.ndarray:
        return self.resampler.run(None, {"visual_tokens": np.ascontiguousarray(visual_tokens, np.float32)})[0]

    def _empty_past(self, batch: int) -> dict[str, np.ndarray]:
        empty = np.zeros((batch, self.kv_heads, 0, self.head_dim), np.float32)
        return {f"past_key_values.{i}.{kind}": empty for i in range(self.layers) for kind in ("key", "value")}

    def _run(self, input_ids, inputs_embeds, past: dict, past_len: int):
        batch, new = input_ids.shape[0], inputs_embeds.shape[1] + input_ids.shape[1]
        feed = {
            "input_ids": input_ids,
            "inputs_embeds": inputs_embeds,
            "attention_mask": np.ones((batch, past_len + new), np.int64),
            "position_ids": np.broadcast_to(np.arange(past_len, past_len + new, dtype=np.int64), (batch, new)),
            **past,
        }
        outputs = self.decoder.run(self.output_names, feed)
        present = {name.replace("present", "past_key_values"): value
                   for name, value in zip(self.output_names[1:], outputs[1:])}
        return outputs[0][:, -1], present  # logits (B, V)

    def logits_without_cache(self, latents: np.ndarray, token_ids: np.ndarray) -> np.ndarray:
        """Next-token logits after [latents; prompt; token_ids], recomputed from scratch (past 0)."""
        ids = np.concatenate([np.broadcast_to(self.prompt_ids, (latents.shape[0], len(self.prompt_ids))), token_ids], axis=1)
        logits, _ = self._run(ids, latents, self._empty_past(latents.shape[0]), 0)
        return logits

    def generate(self, visual_tokens: np.ndarray, max_new_tokens: int | None = None,
                 stop_ids: tuple[int, ...] | None = None, return_logits: bool = False) -> Commentary:
        """Greedy commentary for V^S (B, N, Dv): prefill once, then one id per step."""
        stop_ids = self.stop_ids if stop_ids is None else tuple(stop_ids)
        steps = self.max_new_tokens if max_new_tokens is None else max_new_tokens
        start = time.perf_counter()
        latents = self.latents(visual_tokens)
        batch = latents.shape[0]
        prompt = np.ascontiguousarray(np.broadcast_to(self.prompt_ids, (batch, len(self.prompt_ids))))
        no_prefix = np.zeros((batch, 0, self.hidden), np.float32)
        past, past_len = self._empty_past(batch), 0
        tokens, seen, token_ms, prefill_ms = [], [], [], 0.0
        done = np.zeros(batch, dtype=bool)
        ids, prefix = prompt, latents
        for step in range(steps):
            t0 = time.perf_counter()
            logits, past = self._run(ids, prefix, past, past_len)
            past_len += prefix.shape[1] + ids.shape[1]
            next_token = logits.argmax(axis=-1).astype(np.int64)
            if stop_ids:
                next_token = np.where(done, stop_ids[0], next_token)
                done |= np.isin(next_token, stop_ids)
            tokens.append(next_token)
            if return_logits:
                seen.append(logits)
            elapsed = (time.perf_counter() - (start if step == 0 else t0)) * 1e3
            if step == 0:
                prefill_ms = elapsed  # resampler + prefill + the first token
            else:
                token_ms.append(elapsed)
            ids, prefix = next_token[:, None], no_prefix
            if stop_ids and done.all():
                break
        result = Commentary(
            tokens=np.stack(tokens, axis=1) if tokens else np.zeros((batch, 0), np.int64),
            stop_ids=stop_ids, prefill_ms=prefill_ms, token_ms=token_ms,
            step_logits=np.stack(seen, axis=1) if return_logits and seen else None,
        )
        result.texts = self.decode_text(result.sequences())
        return result

    def decode_text(self, sequences: list[list[int]]) -> list[str]:
        """Text when the bundle ships a tokenizer (and `tokenizers` is installed); otherwise []."""
        path = self.bundle.tokenizer_path
        if path is None:
            return []
        if self._tokenizer is None:
            from tokenizers import Tokenizer  # optional: ids are the contract, text is a convenience

            self._tokenizer = Tokenizer.from_file(str(path))
        return [self._tokenizer.decode(seq) for seq in sequences]
