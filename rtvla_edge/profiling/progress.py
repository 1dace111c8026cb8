"""A progress bar per measured mode, on stderr (stdout is for the report).

On a terminal one line per mode is redrawn after every timed call; in a log (not a TTY) a line is
written at most every few seconds and when the mode ends, so CI logs stay short.
"""

from __future__ import annotations

import sys
import time

LOG_EVERY_S = 5.0


class ProgressBar:
    """`bar(label)` -> an `on_call(done, total)` callback for `timing.measure`."""

    def __init__(self, stream=None, width: int = 24):
        self.stream = stream or sys.stderr
        self.width = width
        self.tty = self.stream.isatty()
        self._open = False  # a redrawn line waits for its newline

    def __call__(self, label: str):
        self.end_line()
        start = last = time.perf_counter()

        def on_call(done: int, total: int) -> None:
            nonlocal last
            now = time.perf_counter()
            filled = self.width * done // total
            line = f"{label:<26} [{'#' * filled}{'.' * (self.width - filled)}] {done}/{total}  {now - start:6.1f} s"
            if self.tty:
                self.stream.write("\r" + line)
                self._open = done < total
                if not self._open:
                    self.stream.write("\n")
            elif done == total or now - last >= LOG_EVERY_S:
                self.stream.write(line + "\n")
                last = now
            self.stream.flush()

        return on_call

    def end_line(self) -> None:
        """Finish a bar that stopped early (a mode that ran out of budget)."""
        if self._open:
            self.stream.write("\n")
            self._open = False
