"""Freed memory handed back to the operating system between the phases of one long process."""

from __future__ import annotations

import ctypes
import functools
import gc


def release_freed_memory() -> None:
    """Collect garbage, then ask glibc to return its free heap pages (`malloc_trim`).

    Why: what a phase frees stays in the process's resident set as free heap until something reuses
    it; after the true-size teacher's export (a 1.2 GB graph parsed, a 3.8 GB model dropped) that was
    3.49 GB of a 3.49 GB RSS, and 0.45 GB after the trim. Where there is no glibc, only the collection runs.
    """
    gc.collect()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@functools.cache
def _malloc_trim():
    try:
        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None
