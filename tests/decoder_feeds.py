"""Random feeds for an exported KV decoder graph, at any batch, new-id, prefix and past length."""

from __future__ import annotations

import numpy as np


def decoder_feed(shape, batch: int, ids: int, prefix: int, past: int, seed: int = 0) -> dict[str, np.ndarray]:
    """`shape` is anything with the decoder's `hidden`, `layers`, `kv_heads` and `head_dim`
    (a LanguageRunner or a KVDecoder)."""
    rng = np.random.default_rng(seed)
    feed = {
        "input_ids": rng.integers(0, 151655, (batch, ids), dtype=np.int64),
        "inputs_embeds": rng.normal(size=(batch, prefix, shape.hidden)).astype(np.float32),
        "attention_mask": np.ones((batch, past + prefix + ids), np.int64),
        "position_ids": np.broadcast_to(np.arange(past, past + prefix + ids), (batch, prefix + ids)).copy(),
    }
    for i in range(shape.layers):
        for kind in ("key", "value"):
            feed[f"past_key_values.{i}.{kind}"] = rng.normal(
                size=(batch, shape.kv_heads, past, shape.head_dim)).astype(np.float32)
    return feed
