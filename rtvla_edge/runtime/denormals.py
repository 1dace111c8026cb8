"""Flush-to-zero and denormals-are-zero on every thread that runs our sessions, not only the one
that opened them.

onnxruntime's `session.set_denormal_as_zero` sets FTZ/DAZ on its own pool threads and on the thread
that opens the session. The thread that calls `run` computes a share of every parallel kernel too,
and a thread that already existed when the session opened (an application's worker pool, a
simulator's callback thread) has neither bit: its share of each softmax over causally masked rows
(finfo.min, whose exponentials are denormal) then runs at denormal speed. Measured here, a
(1, 8, 553, 553) softmax, the driving LM's: 3.1 ms without the bits against 0.5 ms with them, and
a thread made before the open computed half the rows unflushed.

So each runner calls `flush_denormals_on_this_thread()` from the thread it runs on (once per
thread, a thread-local check after that), when any session was opened with `flush_denormals`.
x86-64 Linux (glibc's fegetmode/fesetmode) only; elsewhere it logs once that it cannot, and the
calling thread keeps its mode, as onnxruntime alone would leave it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import platform
import sys
import threading

log = logging.getLogger("rtvla_edge.runtime")

FTZ_DAZ = 0x8040  # MXCSR bit 15 (flush to zero) and bit 6 (denormals are zero)


class _FloatingPointModes(ctypes.Structure):
    """glibc's femode_t on x86-64: the x87 control word, padding, then MXCSR."""

    _fields_ = [("x87_control_word", ctypes.c_ushort), ("reserved", ctypes.c_ushort), ("mxcsr", ctypes.c_uint)]


_state = threading.local()
_requested = False
_libm = None
_libm_missing = False  # looked for once: no such API here
_unavailable_logged = False


def request() -> None:
    """A session was opened with flush_denormals: from now on, threads that run one flush too."""
    global _requested
    _requested = True


def _modes_api():
    """glibc's libm with fegetmode/fesetmode (>= 2.25), loaded once; None off x86-64 Linux."""
    global _libm, _libm_missing
    if _libm is None and not _libm_missing:
        try:
            if sys.platform != "linux" or platform.machine() not in ("x86_64", "AMD64"):
                raise OSError("not x86-64 Linux")
            _libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
            _libm.fegetmode, _libm.fesetmode
        except (OSError, AttributeError):
            _libm, _libm_missing = None, True
    return _libm


def mxcsr() -> int | None:
    """This thread's MXCSR, or None where it cannot be read (not x86-64 Linux)."""
    libm = _modes_api()
    if libm is None:
        return None
    modes = _FloatingPointModes()
    libm.fegetmode(ctypes.byref(modes))
    return modes.mxcsr


def set_this_threads_bits(on: bool) -> bool:
    """Set (or clear) FTZ/DAZ on the calling thread; False where that cannot be done. Clearing is for
    tests and benchmarks that need a thread as onnxruntime alone leaves one it did not open on."""
    libm = _modes_api()
    if libm is None:
        return False
    modes = _FloatingPointModes()
    libm.fegetmode(ctypes.byref(modes))
    modes.mxcsr = modes.mxcsr | FTZ_DAZ if on else modes.mxcsr & ~FTZ_DAZ
    libm.fesetmode(ctypes.byref(modes))
    return True


def flush_denormals_on_this_thread() -> None:
    """Set FTZ/DAZ on the calling thread if a session asked for them and this thread has not yet."""
    global _unavailable_logged
    if not _requested or getattr(_state, "flushed", False):
        return
    _state.flushed = True
    if not set_this_threads_bits(True) and not _unavailable_logged:
        _unavailable_logged = True
        log.info("flush_denormals: cannot set FTZ/DAZ on a calling thread on %s %s; threads that existed "
                 "before a session opened compute denormals at full cost", sys.platform, platform.machine())
