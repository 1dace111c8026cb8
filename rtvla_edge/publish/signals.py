"""SIGTERM (what systemd, docker and CI send) and SIGHUP, cleaned up after like SIGINT.

Python turns SIGINT into KeyboardInterrupt, so `finally` clauses run and a staging directory is
removed; SIGTERM's default action kills the process on the spot and leaves it behind. Within
`terminate_as_exit`, both raise SystemExit(128 + signal number) instead: the same unwinding, and
the exit status a shell reports for a process killed by that signal.
"""

from __future__ import annotations

import contextlib
import signal
import threading

CLEANED_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


def _exit(signum, frame):
    raise SystemExit(128 + signum)


@contextlib.contextmanager
def terminate_as_exit():
    """Only in the main thread (where Python runs handlers), and only for signals still at their
    default action: an application that handles SIGTERM itself keeps its handler."""
    installed = {}
    if threading.current_thread() is threading.main_thread():
        for sig in CLEANED_SIGNALS:
            if signal.getsignal(sig) is signal.SIG_DFL:
                installed[sig] = signal.signal(sig, _exit)
    try:
        yield
    finally:
        for sig, previous in installed.items():
            signal.signal(sig, previous)
