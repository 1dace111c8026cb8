"""The exactness contract of a pruned vocabulary, as numbers.

Greedy decoding with the pruned head must equal greedy decoding with the full head restricted to
the kept ids (the argmax over the kept set), token for token: parity checks that against the
checkpoint (`greedy_generate(keep_ids=...)`). What pruning costs is how often the full model, on
that same trajectory, would have preferred a token outside the set: `outside_steps` counts it
from the full-width logits of each step, so it is reported, never hidden.
"""

from __future__ import annotations

import numpy as np


def outside_steps(full_logits: np.ndarray, kept_ids, show: int = 8) -> dict:
    """full_logits (B, S, V): each step's full-head logits along the restricted trajectory.

    Returns the steps counted, how many had their unrestricted argmax outside `kept_ids`, that
    share, and the first few such (sample, step, id).
    """
    full_logits = np.asarray(full_logits)
    argmax = full_logits.argmax(axis=-1)  # (B, S)
    outside = ~np.isin(argmax, np.asarray(kept_ids))
    where = np.argwhere(outside)
    steps = int(outside.size)
    return {"steps": steps, "outside": int(outside.sum()),
            "share": float(outside.mean()) if steps else 0.0,
            "first": [{"sample": int(b), "step": int(t), "id": int(argmax[b, t])} for b, t in where[:show]]}
