"""Guarded, staged, atomic replacement of an output directory (package docstring).

What `--force` may replace: only a directory that `is_ours` recognises (for bundles: a manifest.json
of our format), and never one that holds something the run reads (the checkpoint, an image folder,
a tokenizer), the current directory, or the staging directory. A symbolic link is refused rather
than followed: replacing it would replace the link, not what it points to.

Names of the hidden siblings, `.{name}.partial-{host}-{pid}-{random}` (being written) and
`.{name}.old-{host}-{pid}-{random}` (the replaced directory, between the two renames of a swap),
say who made them, so a later run on the same host can tell a crash's leftovers (dead pid) from a
run still in progress. A leftover `.old-` directory whose target is missing is the previous
bundle of a swap that crashed between its renames: it is put back, not deleted.
"""

from __future__ import annotations

import os
import shutil
import socket
import uuid
from pathlib import Path
from typing import Callable, Iterable

from rtvla_edge.core.errors import OutputDirError

STAGING, ASIDE = "partial", "old"


def absolute(out: str | os.PathLike) -> Path:
    """`out` made absolute without following links: `.` and `..` name the directories they are,
    so their parent (where staging happens) is never inside them."""
    return Path(os.path.abspath(out))


def check_target(out: Path, *, force: bool, is_ours: Callable[[Path], bool], kind: str,
                 inputs: Iterable[tuple[str, Path]] = ()) -> None:
    """Refuse, with OutputDirError, any output directory this run must not write or replace.

    `inputs`: (what, path) of everything the run reads, e.g. ("the checkpoint", ckpt).
    """
    out = absolute(out)
    if out.is_symlink():
        raise OutputDirError(f"output {out}: is a symbolic link; give the directory itself")
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"output {out}: expected a directory path, found a file")
    parent = out.parent
    if not parent.is_dir():
        raise OutputDirError(f"output {out}: parent directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputDirError(f"output {out}: cannot write in {parent} (permission denied)")
    resolved = out.resolve()
    protected = [("the current directory", Path.cwd()), *inputs]
    for what, path in protected:
        path = Path(os.path.abspath(path)).resolve()
        if path == resolved or path.is_relative_to(resolved):
            raise OutputDirError(f"output {out}: {'is' if path == resolved else 'contains'} {what} ({path}); "
                                 f"refusing to write the {kind} there")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise OutputDirError(f"output {out}: exists and is not empty (pass --force to replace a {kind})")
        if not is_ours(out):
            raise OutputDirError(f"output {out}: exists and is not a {kind} (--force replaces only a {kind}); "
                                 f"refusing to delete it")


def staging(out: Path) -> Path:
    """A new, empty hidden sibling of `out` to build the replacement in."""
    out = absolute(out)
    path = _sibling(out, STAGING)
    try:
        path.mkdir()
    except OSError as exc:  # root passes os.access everywhere; the filesystem has the last word
        raise OutputDirError(f"output {out}: cannot write in {out.parent} ({exc.strerror})") from None
    return path


def swap_in(built: Path, out: Path) -> None:
    """Put `built` at `out`: rename the old directory aside, rename the new one in, remove the old.

    Between the two renames `out` is briefly absent, never half-written; if the second rename fails,
    the old directory is put back.
    """
    out = absolute(out)
    try:
        if not os.path.lexists(out) or (out.is_dir() and not any(out.iterdir())):
            os.replace(built, out)  # POSIX rename replaces an empty directory
            return
        aside = _sibling(out, ASIDE)
        os.rename(out, aside)
        try:
            os.rename(built, out)
        except BaseException:
            os.rename(aside, out)
            raise
    except OSError as exc:
        raise OutputDirError(f"output {out}: could not move the new directory into place ({exc})") from None
    shutil.rmtree(aside, ignore_errors=True)  # a leftover is removed by the next run's remove_stale


def remove_stale(out: Path) -> list[str]:
    """Remove staging directories of `out` left by dead processes of this host (put a crashed
    swap's old directory back); returns what was done, one line each."""
    out = absolute(out)
    done = []
    if not out.parent.is_dir():
        return done
    host = socket.gethostname()
    for entry in sorted(out.parent.iterdir()):
        for role in (STAGING, ASIDE):
            prefix = f".{out.name}.{role}-"
            if not entry.name.startswith(prefix) or not entry.is_dir() or entry.is_symlink():
                continue
            parts = entry.name[len(prefix):].rsplit("-", 2)
            if len(parts) != 3 or parts[0] != host or not parts[1].isdigit() or _alive(int(parts[1])):
                continue
            if role == ASIDE and not os.path.lexists(out):
                os.rename(entry, out)
                done.append(f"restored {out} from {entry.name}, left by a crashed run (pid {parts[1]})")
            else:
                shutil.rmtree(entry, ignore_errors=True)
                done.append(f"removed {entry}, left by a run that ended (pid {parts[1]})")
    return done


def _sibling(out: Path, role: str) -> Path:
    return out.parent / f".{out.name}.{role}-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True
