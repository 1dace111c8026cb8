"""The language runner: resampler + one KV-cached decoder graph, greedy decoding (torch-free).

    prefill:  inputs_embeds = latents a^k, input_ids = prompt, past length 0   -> logits, present
    step t:   inputs_embeds length 0, input_ids = [token t-1], past = present  -> logits, present

The prefix is never recomputed: each step feeds one id against the previous step's KV tensors,
which stay onnxruntime values between steps (runtime.kv_decoder); only the last position's logits
come back to the host, for the argmax.

A bundle exported with a pruned vocabulary (`runtime.vocabulary`) has a decoder whose logits cover
only the kept ids and whose input_ids are positions among them. The runner works in positions
between steps (the argmax is a position and is fed back as one) and maps them to token ids once, at
the end: callers, `Commentary.tokens` and the tokenizer see real ids either way; `step_logits`
columns are then the kept ids in order (`Commentary.vocab_ids`).

The pieces are separate so that other decoders with the same flat-KV contract (the teacher's) can
reuse them: `KVDecoder` (one decoder session, `step(ids, embeds, cache) -> (outputs, cache)`) and
`KVCache` (the past) in runtime.kv_decoder, `greedy` (the token loop) here.
"""

from __future__ import annotations

import numbers
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rtvla_edge.core.errors import InputError, VocabError
from rtvla_edge.core.tokens import before_stop
from rtvla_edge.runtime.denormals import flush_denormals_on_this_thread
from rtvla_edge.runtime.kv_decoder import KVDecoder, check_token_ids
from rtvla_edge.runtime.manifest import Bundle, as_bundle
from rtvla_edge.runtime.session import SessionConfig, SessionStatus, one_shot, open_graph
from rtvla_edge.runtime.vocabulary import bundle_vocabulary


@dataclass
class Commentary:
    tokens: np.ndarray  # (B, steps) int64 greedy ids; after a sample stops its stop id repeats
    stop_ids: tuple[int, ...]
    prefill_ms: float
    token_ms: list[float]  # one per decode step after the prefill
    step_logits: np.ndarray | None = None  # (B, steps, V) when asked for; V = len(vocab_ids) when pruned
    texts: list[str] = field(default_factory=list)
    vocab_ids: np.ndarray | None = None  # a pruned bundle's kept ids: the token id of each logits column

    def sequences(self) -> list[list[int]]:
        """Per sample, the ids before the first stop token."""
        return before_stop(self.tokens.tolist(), self.stop_ids)


def check_new_tokens(steps: object, used_positions: int, max_positions: int) -> int:
    """max_new_tokens as an int that fits the decoder: `used_positions` (latents or image embeds,
    prompt ids, and anything fed after the commentary) plus the new tokens within the bundle's
    `language.max_positions`, which bounds the KV cache a generation may grow."""
    if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
        raise InputError(f"max_new_tokens: expected an int >= 0, found {steps!r}")
    room = max_positions - used_positions
    if steps > room:
        raise InputError(f"max_new_tokens: expected at most {max(room, 0)} (the bundle's decoder holds "
                         f"language.max_positions = {max_positions} positions, {used_positions} of them taken "
                         f"before the commentary), found {steps}")
    return int(steps)


@dataclass
class GreedyResult:
    tokens: np.ndarray  # (B, steps)
    first_ms: float  # the call that produced the first logits (the prefill), and its argmax
    token_ms: list[float]  # each later step
    step_logits: np.ndarray | None


def greedy(next_logits, batch: int, steps: int, stop_ids: tuple[int, ...], return_logits: bool) -> GreedyResult:
    """Up to `steps` greedy ids; `next_logits(None)` is the prefill, `next_logits(ids (B,))` a step.

    Stops early once every sample has emitted a stop id; a finished sample repeats its first one.
    """
    tokens = np.zeros((batch, steps), np.int64)
    done = np.zeros(batch, dtype=bool)
    seen, token_ms, first_ms, produced = [], [], 0.0, 0
    for step in range(steps):
        t0 = time.perf_counter()
        logits = next_logits(None if step == 0 else tokens[:, step - 1])
        next_token = logits.argmax(axis=-1)
        if stop_ids:
            next_token = np.where(done, stop_ids[0], next_token)
            done |= np.isin(next_token, stop_ids)
        tokens[:, step] = next_token
        if return_logits:
            seen.append(logits)  # each step's own onnxruntime output: no copy needed
        produced = step + 1
        elapsed = (time.perf_counter() - t0) * 1e3
        if step == 0:
            first_ms = elapsed
        else:
            token_ms.append(elapsed)
        if stop_ids and done.all():
            break
    step_logits = np.stack(seen, axis=1) if return_logits and seen else None
    return GreedyResult(tokens[:, :produced], first_ms, token_ms, step_logits)


class LanguageRunner:
    """Greedy commentary from a bundle's resampler and decoder. `bundle`: a bundle directory or an
    opened Bundle; `trusted_keys`: when given, the bundle must be signed by one of them."""

    def __init__(self, bundle: "str | Path | Bundle", session_config: SessionConfig = SessionConfig(), *,
                 trusted_keys=None):
        self.bundle = bundle = as_bundle(bundle, trusted_keys)
        self.resampler, status_r = open_graph(bundle, "resampler", one_shot(session_config))
        self.decoder, status_d = open_graph(bundle, "decoder", session_config)
        self.status: tuple[SessionStatus, ...] = (status_r, status_d)
        self.kv = KVDecoder(self.decoder, bundle.manifest["graphs"]["decoder"])
        self.layers, self.kv_heads = self.kv.layers, self.kv.kv_heads
        self.head_dim, self.hidden = self.kv.head_dim, self.kv.hidden
        self.output_names = self.kv.output_names
        self.visual_shape = tuple(bundle.graphs["resampler"].input("visual_tokens").shape[1:])
        self.prompt_ids = np.asarray(bundle.language["prompt_ids"], dtype=np.int64)
        self.stop_ids = tuple(bundle.language["stop_ids"])
        self.max_new_tokens = int(bundle.language["max_new_tokens"])
        self.max_positions = int(bundle.language["max_positions"])
        self.num_latents = int(bundle.graphs["resampler"].output("latents").shape[1])
        self._tokenizer = None
        self.vocab = bundle_vocabulary(bundle.root, bundle.language)
        self.vocab_ids = None if self.vocab is None else np.asarray(self.vocab.ids, np.int64)
        self._prompt_inputs = self.graph_ids(self.prompt_ids, "the bundle's prompt ids")

    def graph_ids(self, token_ids, what: str) -> np.ndarray:
        """Token ids -> what the decoder's input_ids take: the ids, or positions in a pruned vocabulary."""
        token_ids = np.asarray(token_ids, np.int64)
        if self.vocab is None:
            return token_ids
        try:
            return np.asarray(self.vocab.positions(token_ids.ravel(), what), np.int64).reshape(token_ids.shape)
        except VocabError as exc:
            raise InputError(str(exc)) from None

    def token_ids(self, graph_ids: np.ndarray) -> np.ndarray:
        """The decoder's outputs (argmax positions in a pruned vocabulary) -> token ids."""
        return graph_ids if self.vocab is None else self.vocab_ids[graph_ids]

    def max_tokens_for(self, steps: object) -> int:
        """`steps` checked against the room the decoder has after the latents and the prompt."""
        return check_new_tokens(steps, self.num_latents + len(self.prompt_ids), self.max_positions)

    def latents(self, visual_tokens: np.ndarray) -> np.ndarray:
        visual_tokens = check_visual_tokens(visual_tokens, self.visual_shape)
        flush_denormals_on_this_thread()
        return self.resampler.run(None, {"visual_tokens": visual_tokens})[0]

    def prompt(self, batch: int) -> np.ndarray:
        """The prompt as the decoder reads it (positions in a pruned vocabulary), (B, P)."""
        prompt = self._prompt_inputs
        return np.ascontiguousarray(np.broadcast_to(prompt, (batch, len(prompt))))

    def logits_without_cache(self, latents: np.ndarray, token_ids: np.ndarray) -> np.ndarray:
        """Next-token logits after [latents; prompt; token_ids], recomputed from scratch (past 0)."""
        batch = latents.shape[0]
        if self.vocab is None:  # a pruned vocabulary's graph_ids names any id outside it
            check_token_ids("token_ids", token_ids, self.kv.vocab_size)
        ids = np.concatenate([self.prompt(batch), self.graph_ids(token_ids, "token_ids")], axis=1)
        outputs, _ = self.kv.step(ids, latents, self.kv.empty_cache(batch))
        return outputs["logits"]

    def generate(self, visual_tokens: np.ndarray, max_new_tokens: int | None = None,
                 stop_ids: tuple[int, ...] | None = None, return_logits: bool = False) -> Commentary:
        """Greedy commentary for V^S (B, N, Dv): prefill once, then one id per step."""
        stop_ids = self.stop_ids if stop_ids is None else tuple(stop_ids)
        steps = self.max_tokens_for(self.max_new_tokens if max_new_tokens is None else max_new_tokens)
        graph_stops = tuple(int(i) for i in self.graph_ids(stop_ids, "stop_ids"))
        start = time.perf_counter()
        latents = self.latents(visual_tokens)
        batch = latents.shape[0]
        prompt, no_embeds = self.prompt(batch), self.kv.no_embeds(batch)
        self.kv.reserve(batch, latents.shape[1] + prompt.shape[1] + steps)
        cache = self.kv.empty_cache(batch)

        def next_logits(last_ids):
            nonlocal cache
            if last_ids is None:
                outputs, cache = self.kv.step(prompt, latents, cache)
            else:
                outputs, cache = self.kv.step(last_ids[:, None], no_embeds, cache)
            return outputs["logits"]

        setup_ms = (time.perf_counter() - start) * 1e3  # the resampler, mostly
        result = greedy(next_logits, batch, int(steps), graph_stops, return_logits)
        commentary = Commentary(
            tokens=self.token_ids(result.tokens), stop_ids=stop_ids, prefill_ms=setup_ms + result.first_ms,
            token_ms=result.token_ms, step_logits=result.step_logits, vocab_ids=self.vocab_ids,
        )
        commentary.texts = self.decode_text(commentary.sequences())
        return commentary

    def tokenizer(self):
        """The bundle's tokenizer (a `tokenizers.Tokenizer`, loaded once), or None when it ships none."""
        path = self.bundle.tokenizer_path
        if path is not None and self._tokenizer is None:
            from tokenizers import Tokenizer  # optional: ids are the contract, text is a convenience

            self._tokenizer = Tokenizer.from_file(str(path))
        return self._tokenizer

    def decode_text(self, sequences: list[list[int]]) -> list[str]:
        """Text when the bundle ships a tokenizer (and `tokenizers` is installed); otherwise []."""
        tokenizer = self.tokenizer()
        return [] if tokenizer is None else [tokenizer.decode(seq) for seq in sequences]


def check_visual_tokens(value: object, shape: tuple) -> np.ndarray:
    """V^S as the resampler takes it: (B, N, D) finite float32, C-contiguous."""
    if not isinstance(value, np.ndarray):
        raise InputError(
            f"visual_tokens: expected a numpy array (B, {shape[0]}, {shape[1]}), found {type(value).__name__}")
    if value.dtype.kind != "f":
        raise InputError(f"visual_tokens: expected floats, found dtype {value.dtype}")
    if value.ndim != 3 or value.shape[0] < 1 or tuple(value.shape[1:]) != shape:
        raise InputError(f"visual_tokens: expected shape (B, {shape[0]}, {shape[1]}) with B >= 1, found {value.shape}")
    if not np.isfinite(value).all():
        raise InputError("visual_tokens: expected finite values, found NaN or inf")
    return np.ascontiguousarray(value, np.float32)
