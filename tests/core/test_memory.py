"""release_freed_memory: freed heap goes back to the operating system (Linux, glibc)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from rtvla_edge.core.memory import _malloc_trim, release_freed_memory


def resident_bytes() -> int:
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096


@pytest.mark.skipif(not sys.platform.startswith("linux") or _malloc_trim() is None, reason="needs Linux with glibc")
def test_freed_small_allocations_leave_the_resident_set():
    # ~240 MB from glibc's heap (pieces above Python's small-object allocator and below malloc's mmap
    # threshold); one piece in 16 stays alive, so the freed ones are holes that free() never returns.
    chunks = [bytearray(4000) for _ in range(60_000)]
    survivors = chunks[::16]
    del chunks
    held = resident_bytes()
    release_freed_memory()
    assert resident_bytes() < held - 150e6
    assert len(survivors) == 3750 and all(len(piece) == 4000 for piece in survivors)  # untouched
