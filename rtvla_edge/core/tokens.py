"""Token-id helpers shared by the torch models and the torch-free runtime (plain Python only)."""

from __future__ import annotations


def before_stop(rows: list[list[int]], stop_ids: tuple[int, ...]) -> list[list[int]]:
    """Per row, the ids before the first stop id (a batch keeps emitting stop ids once done)."""
    out = []
    for row in rows:
        cut = next((i for i, token in enumerate(row) if token in stop_ids), len(row))
        out.append(row[:cut])
    return out
