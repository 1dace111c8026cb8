"""The teacher's runner: SimLingo's prefix, KV decoder and waypoint heads chained in onnxruntime (torch-free).

    driving:  prefix -> decoder(prefix_embeds, driving_ids) -> decoder(query_embeds) -> waypoint_heads
    explain:  prefix -> greedy commentary -> decoder(" Waypoints:") -> decoder(query_embeds) -> waypoint_heads

explain(use_cache=False) is SimLingo as shipped: every step, and the waypoint pass, feeds the whole
sequence again from position 0. use_cache=True prefills once, then feeds one id per step, and the
waypoint pass feeds only what the cache lacks. Both run the same graphs on the same runtime, so
their timings differ by the decoding strategy alone.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from rtvla_edge.core.errors import InputError
from rtvla_edge.core.tokens import before_stop
from rtvla_edge.runtime.denormals import flush_denormals_on_this_thread
from rtvla_edge.runtime.kv_decoder import KVCache, KVDecoder
from rtvla_edge.runtime.language import check_new_tokens, greedy
from rtvla_edge.runtime.manifest import Bundle
from rtvla_edge.runtime.session import SessionConfig, SessionStatus, one_shot, open_graph


@dataclass
class Driving:
    path: np.ndarray  # (B, 20, 2) m, ego frame
    speed_waypoints: np.ndarray  # (B, 10, 2) m, ego frame
    prefix_ms: float  # vision encoder, projector, prompt ids
    decoder_ms: float  # the prompt pass and the query pass
    heads_ms: float


@dataclass
class Explanation:
    tokens: np.ndarray  # (B, steps) greedy ids; after a sample stops its stop id repeats
    path: np.ndarray  # (B, 20, 2) m, from the waypoint pass after "{commentary} Waypoints:"
    speed_waypoints: np.ndarray  # (B, 10, 2) m
    stop_ids: tuple[int, ...]
    prefix_ms: float
    prefill_ms: float  # the first decoder pass, which chooses the first token
    token_ms: list[float]  # one per later token
    waypoints_ms: float  # the " Waypoints:" and query passes and the heads
    step_logits: np.ndarray | None = None  # (B, steps, V) when asked for
    states: "DecoderStates | None" = None  # when asked for (return_states)

    def sequences(self) -> list[list[int]]:
        """Per sample, the ids before the first stop token."""
        return before_stop(self.tokens.tolist(), self.stop_ids)


@dataclass
class DecoderStates:
    """What a commentary left in the decoder, for parity's KV-cache check (validate.parity_runs):
    the final-norm hidden state from which each step's token was chosen, and the cache after the
    waypoint pass, which holds every layer's keys and values at every position of the sequence."""

    step_hidden: np.ndarray  # (B, steps, hidden): the last fed position of each step's pass
    cache: list[np.ndarray]  # per past_key_values.{i}.key|value: (B, kv_heads, positions, head_dim)


@dataclass
class Recomputation:
    """The whole sequence of a commentary fed once from position 0 (`TeacherRunner.recompute`)."""

    text_hidden: np.ndarray  # (B, text positions, hidden): [prefix; prompt; tokens; " Waypoints:"]
    cache: list[np.ndarray]  # as DecoderStates.cache
    path: np.ndarray
    speed_waypoints: np.ndarray


def check_speed(speed: np.ndarray, integer_digits: int) -> None:
    """Refuse speeds the prefix graph cannot spell: its arithmetic has `integer_digits` digits
    before the decimal point and would silently drop a hundreds digit or garble a negative."""
    tenths = np.round(np.asarray(speed, np.float32).astype(np.float64) * 10)  # the graph's rounding
    limit = 10 ** (integer_digits + 1)
    if not np.isfinite(tenths).all() or (tenths < 0).any() or (tenths >= limit).any():
        raise InputError(f"speed: expected finite values in [0, {(limit - 1) / 10:.1f}] m/s after rounding to "
                         f"0.1, found {np.asarray(speed).reshape(-1).tolist()}")


class TeacherRunner:
    def __init__(self, bundle: Bundle, session_config: SessionConfig = SessionConfig()):
        self.bundle = bundle
        self.prefix_session, status_p = open_graph(bundle, "prefix", one_shot(session_config))
        decoder, status_d = open_graph(bundle, "decoder", session_config)
        self.heads, status_h = open_graph(bundle, "waypoint_heads", one_shot(session_config))
        self.status: tuple[SessionStatus, ...] = (status_p, status_d, status_h)
        graphs = bundle.manifest["graphs"]
        self.kv = KVDecoder(decoder, graphs["decoder"])
        self.speed_digits = int(graphs["prefix"]["speed_text"]["integer_digits"])
        self.after_commentary_ids = np.asarray(graphs["waypoint_heads"]["after_commentary_ids"], np.int64)
        self.prefix_names = [o.name for o in self.prefix_session.get_outputs()]
        self.stop_ids = tuple(bundle.language["stop_ids"])
        self.max_new_tokens = int(bundle.language["max_new_tokens"])
        self.max_positions = int(bundle.language["max_positions"])

    def prefix(self, image: np.ndarray, speed: np.ndarray, target_points: np.ndarray) -> dict[str, np.ndarray]:
        """prefix_embeds, commentary_ids, driving_ids and query_embeds of a batch of scenes."""
        check_speed(speed, self.speed_digits)
        flush_denormals_on_this_thread()
        feed = {"image": np.ascontiguousarray(image, np.uint8), "speed": np.ascontiguousarray(speed, np.float32),
                "target_points": np.ascontiguousarray(target_points, np.float32)}
        return dict(zip(self.prefix_names, self.prefix_session.run(self.prefix_names, feed)))

    def driving(self, image: np.ndarray, speed: np.ndarray, target_points: np.ndarray) -> Driving:
        """Vision-only mode: [prefix; speed text; "Predict the waypoints."; queries] -> waypoints."""
        start = time.perf_counter()
        prefix = self.prefix(image, speed, target_points)
        prefix_ms = (time.perf_counter() - start) * 1e3
        return dataclasses.replace(self.driving_from_prefix(prefix), prefix_ms=prefix_ms)

    def driving_from_prefix(self, prefix: dict[str, np.ndarray]) -> Driving:
        """`driving` after the prefix graph: for a caller that runs several modes on one frame and
        has `prefix(...)` already (the vision encoder is most of a frame). prefix_ms is 0."""
        start = time.perf_counter()
        batch = prefix["prefix_embeds"].shape[0]
        _, hidden, _ = self._query_pass(prefix, prefix["driving_ids"], prefix["prefix_embeds"], self.kv.empty_cache(batch))
        after_decoder = time.perf_counter()
        path, speed_waypoints = self.heads.run(None, {"query_hidden_states": hidden})
        end = time.perf_counter()
        return Driving(path, speed_waypoints, prefix_ms=0.0,
                       decoder_ms=(after_decoder - start) * 1e3, heads_ms=(end - after_decoder) * 1e3)

    def explain(self, image: np.ndarray, speed: np.ndarray, target_points: np.ndarray, max_new_tokens: int | None,
                use_cache: bool, stop_ids: tuple[int, ...] | None = None, return_logits: bool = False) -> Explanation:
        """Greedy commentary, then the waypoint pass after "{commentary} Waypoints:".

        max_new_tokens None: the bundle's limit; stop_ids None: the bundle's, () to disable stopping.
        """
        steps = self.max_new_tokens if max_new_tokens is None else max_new_tokens
        check_new_tokens(steps, 0, self.max_positions)  # the type, and a first bound before the prefix runs
        start = time.perf_counter()
        prefix = self.prefix(image, speed, target_points)
        prefix_ms = (time.perf_counter() - start) * 1e3
        explanation = self.explain_from_prefix(prefix, steps, use_cache, stop_ids, return_logits)
        return dataclasses.replace(explanation, prefix_ms=prefix_ms)

    def explain_from_prefix(self, prefix: dict[str, np.ndarray], max_new_tokens: int | None, use_cache: bool,
                            stop_ids: tuple[int, ...] | None = None, return_logits: bool = False,
                            return_states: bool = False) -> Explanation:
        """`explain` after the prefix graph (see `driving_from_prefix`); prefix_ms is 0.
        return_states: also keep each step's hidden state and the final cache (`DecoderStates`)."""
        stop_ids = self.stop_ids if stop_ids is None else tuple(stop_ids)
        steps = self.max_new_tokens if max_new_tokens is None else max_new_tokens
        batch = prefix["prefix_embeds"].shape[0]
        # The next pass feeds `embeds` and `ids` after `cache`.
        cache, embeds, ids = self.kv.empty_cache(batch), prefix["prefix_embeds"], prefix["commentary_ids"]
        around = embeds.shape[1] + ids.shape[1] + len(self.after_commentary_ids) + prefix["query_embeds"].shape[1]
        steps = check_new_tokens(steps, around, self.max_positions)
        self.kv.reserve(batch, around + steps)
        step_hidden = []

        def pass_cache() -> KVCache:
            # As shipped, every pass starts from an empty cache (a fused decoder's is written in place).
            return cache if use_cache else self.kv.empty_cache(batch)

        def next_logits(last_ids):
            nonlocal cache, embeds, ids
            if last_ids is not None:  # the token just chosen joins what the next pass feeds
                ids = np.concatenate([ids, last_ids[:, None]], axis=1)
            outputs, extended = self.kv.step(ids, embeds, pass_cache())
            if return_states:
                step_hidden.append(outputs["hidden_states"][:, -1])
            if use_cache:  # later passes feed only what this one has not
                cache, embeds, ids = extended, self.kv.no_embeds(batch), ids[:, :0]
            # else SimLingo as shipped: the cache stays empty, each pass feeds the whole sequence
            return outputs["logits"]

        result = greedy(next_logits, batch, int(steps), stop_ids, return_logits)
        t0 = time.perf_counter()
        after = np.broadcast_to(self.after_commentary_ids, (batch, len(self.after_commentary_ids)))
        # The last token chosen has not been fed yet (nothing, when no token was asked for).
        waypoint_ids = np.concatenate([ids, result.tokens[:, -1:], after], axis=1)
        _, hidden, cache = self._query_pass(prefix, waypoint_ids, embeds, pass_cache())
        path, speed_waypoints = self.heads.run(None, {"query_hidden_states": hidden})
        states = None
        if return_states:
            states = DecoderStates(np.stack(step_hidden, axis=1) if step_hidden else np.zeros((batch, 0, self.kv.hidden),
                                                                                            np.float32),
                                   cache.arrays())
        return Explanation(
            tokens=result.tokens, path=path, speed_waypoints=speed_waypoints, stop_ids=stop_ids,
            prefix_ms=0.0, prefill_ms=result.first_ms, token_ms=result.token_ms,
            waypoints_ms=(time.perf_counter() - t0) * 1e3, step_logits=result.step_logits, states=states,
        )

    def recompute(self, prefix: dict[str, np.ndarray], tokens: np.ndarray) -> Recomputation:
        """[prefix; commentary prompt; tokens; " Waypoints:"; queries] in one pass from position 0: the
        sequence a KV-cached `explain_from_prefix` of `tokens` built step by step, fed whole once
        (the last pass SimLingo as shipped makes). Its states are what the cache's must equal."""
        batch = tokens.shape[0]
        after = np.broadcast_to(self.after_commentary_ids, (batch, len(self.after_commentary_ids)))
        text = np.concatenate([prefix["commentary_ids"], tokens, after], axis=1)
        text_hidden, hidden, cache = self._query_pass(prefix, text, prefix["prefix_embeds"], self.kv.empty_cache(batch))
        path, speed_waypoints = self.heads.run(None, {"query_hidden_states": hidden})
        return Recomputation(text_hidden, cache.arrays(), path, speed_waypoints)

    def _query_pass(self, prefix: dict, ids: np.ndarray, embeds: np.ndarray,
                    cache: KVCache) -> tuple[np.ndarray, np.ndarray, KVCache]:
        """Feed the text the cache lacks, then the queries (which follow text, so a second call):
        (the text positions' final hidden states, the queries' (B, 30, hidden), the cache after both)."""
        batch = ids.shape[0]
        text, cache = self.kv.step(ids, embeds, cache)
        outputs, cache = self.kv.step(np.zeros((batch, 0), np.int64), prefix["query_embeds"], cache)
        return text["hidden_states"], outputs["hidden_states"], cache
