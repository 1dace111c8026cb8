"""A fleet job's results file: JSON lines, appended one whole batch at a time, resumable.

Why JSON lines and not Parquet: a long job must survive being killed at any moment and continue
where it stopped. A JSON-lines file grows by appending, and a row is on disk once its line is; a
Parquet file is written at close (its footer indexes everything before it), so a killed run loses
every row of the file it was writing, and resuming means a new file per attempt. The rows are
small (~1 kB: tokens, text, a path), and people read them with `jq`, `grep` or
`pandas.read_json(lines=True)`; convert to Parquet after the run if a warehouse wants it.

How it stays exact under crashes and reruns:
- one writer: only the driver process appends (workers return rows, never write);
- each batch of rows is one `write` of whole lines, then `fsync`: after a crash the file holds
  whole lines, plus at most one torn last line (no newline), which the next open removes;
- every row has a `key` (log content, frame, bundle, settings: `logs.result_key`); a key already
  in the file is never written again, so a batch retried by Ray cannot duplicate a row, and a
  rerun skips what is there;
- an exclusive lock (a `.NAME.lock` file beside it) keeps two runs from appending to one file.

A failed frame's row counts as done, so a rerun does not retry it (its error is deterministic
more often than not); `retry_failed=True` first rewrites the file without the failed rows
(to a temporary file, renamed over it), then those frames are run again.
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

from rtvla_edge.core.errors import ResultsFileError
from rtvla_edge.core.schema import Object, String, check
from rtvla_edge.core.untrusted import bounded_lines, parse_json
from rtvla_edge.fleet.explainer import ROW_FORMAT

# A row is ~1 kB (tokens, text, a path); a line of more than 1 MiB is none of ours. The file itself
# grows with the job (a few MB to a few GB) and is read a line at a time.
MAX_ROW_BYTES = 1 << 20
ROW = Object({"format": String(choices=(ROW_FORMAT,)), "key": String(), "status": String(choices=("ok", "failed"))},
             extra=True)


class ResultsFile:
    def __init__(self, path: str | os.PathLike, *, retry_failed: bool = False):
        self.path = Path(path)
        if self.path.is_dir():
            raise ResultsFileError(f"--out {self.path}: is a directory; expected a .jsonl file path")
        if not self.path.parent.is_dir():
            raise ResultsFileError(f"--out {self.path}: its folder {self.path.parent} does not exist")
        self._lock = self._acquire_lock()
        try:
            self.status: dict[str, str] = {}  # key -> "ok" | "failed", for the rows in the file
            self.repaired_bytes = self._read_existing()
            self.retried = self._drop_failed() if retry_failed else 0
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except BaseException:
            self._release_lock()
            raise

    def __contains__(self, key: str) -> bool:
        return key in self.status

    def append(self, rows: list[dict]) -> list[dict]:
        """Write the rows whose key the file lacks (one write, then fsync); return those written."""
        fresh, keys = [], set()
        for row in rows:
            if row["key"] not in self.status and row["key"] not in keys:
                fresh.append(row)
                keys.add(row["key"])
        if fresh:
            data = "".join(json.dumps(row) + "\n" for row in fresh).encode("utf-8")
            try:
                written = os.write(self._fd, data)
                if written != len(data):  # a full disk: the torn line is removed at the next open
                    raise OSError(f"short write ({written} of {len(data)} bytes)")
                os.fsync(self._fd)
            except OSError as exc:
                raise ResultsFileError(f"--out {self.path}: could not be written ({exc}); the rows before this "
                                       f"batch are intact and a rerun continues from them") from exc
            for row in fresh:
                self.status[row["key"]] = row["status"]
        return fresh

    def close(self) -> None:
        os.close(self._fd)
        self._release_lock()

    def __enter__(self) -> "ResultsFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- opening ---------------------------------------------------------------------------------
    def _acquire_lock(self) -> int:
        lock_path = self.path.with_name(f".{self.path.name}.lock")
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ResultsFileError(f"--out {self.path}: another run is writing it (lock {lock_path} is held); "
                                   f"wait for it or write elsewhere") from None
        return fd

    def _release_lock(self) -> None:
        fcntl.flock(self._lock, fcntl.LOCK_UN)
        os.close(self._lock)

    def _read_existing(self) -> int:
        """Load the keys already written; cut a torn last line. Returns the bytes cut."""
        if not self.path.exists():
            return 0
        complete = 0
        for number, line in enumerate(self._lines(), start=1):
            if not line.endswith(b"\n"):  # only the last line can lack it: a write the crash cut short
                break
            row = self._parse(line, number)
            if row["key"] in self.status:
                raise ResultsFileError(f"--out {self.path}: line {number} repeats key {row['key']!r}; this file "
                                       f"was not written by one fleet job (or was edited)")
            self.status[row["key"]] = row["status"]
            complete += len(line)
        torn = self.path.stat().st_size - complete
        if torn:
            with open(self.path, "r+b") as f:
                f.truncate(complete)
                f.flush()
                os.fsync(f.fileno())
        return torn

    def _lines(self):
        return bounded_lines(self.path, MAX_ROW_BYTES, label=f"--out {self.path}", error=ResultsFileError)

    def _parse(self, line: bytes, number: int) -> dict:
        try:
            row = parse_json(line, label="the line", kind="a result row", error=ResultsFileError)
            check(row, ROW, label="the line", error=ResultsFileError)
        except ResultsFileError as exc:
            raise ResultsFileError(f"--out {self.path}: line {number} is not a {ROW_FORMAT} row ({exc}); "
                                   f"refusing to append to a file this job did not write", exc.field) from None
        return row

    def _drop_failed(self) -> int:
        failed = {k for k, v in self.status.items() if v == "failed"}
        if not failed:
            return 0
        partial = self.path.with_name(f".{self.path.name}.partial")
        with open(partial, "wb") as f:
            for number, line in enumerate(self._lines(), start=1):
                if self._parse(line, number)["key"] not in failed:
                    f.write(line)
            f.flush()
            os.fsync(f.fileno())
        os.replace(partial, self.path)
        for key in failed:
            del self.status[key]
        return len(failed)
