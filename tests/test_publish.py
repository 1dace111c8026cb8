"""Output directories: `--force` never deletes what is not a bundle of ours, nor a directory holding
an input, the current directory or the staging directory; a replacement is swapped in whole; an
interrupted run (SIGINT, SIGTERM, a crash) leaves nothing behind for long."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from rtvla_edge.cli import main
from rtvla_edge.core.errors import OutputDirError
from rtvla_edge.exporters.bundle import export_bundle
from rtvla_edge.exporters.publishing import check_output_dir
from rtvla_edge.publish import check_target, remove_stale, staging, swap_in
from rtvla_edge.runtime.manifest import is_bundle_dir


def make_bundle_like(path: Path, marker: str) -> Path:
    """A directory `is_bundle_dir` accepts (a manifest of our format), with a marker file."""
    path.mkdir()
    (path / "manifest.json").write_text(json.dumps({"format": "rtvla-edge/bundle", "schema_version": 1}))
    (path / "marker").write_text(marker)
    return path


# --- the guard -------------------------------------------------------------------------------------
def test_force_refuses_a_directory_that_is_not_a_bundle(tmp_path, tiny_ckpt):
    precious = tmp_path / "work"
    precious.mkdir()
    (precious / "notes.txt").write_text("a week of work")
    with pytest.raises(OutputDirError, match=r"exists and is not a bundle \(--force replaces only a bundle\); "
                                             r"refusing to delete it"):
        export_bundle(tiny_ckpt, precious, force=True, samples=1)
    assert (precious / "notes.txt").read_text() == "a week of work"


def test_export_into_the_current_directory_is_refused_and_keeps_the_checkpoint(tmp_path, tiny_ckpt, monkeypatch):
    """The reported case: `export ckpt.pt -o . --force` deleted the working directory, checkpoint included."""
    ckpt = tmp_path / "ckpt.pt"
    ckpt.write_bytes(tiny_ckpt.read_bytes())
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(main, ["export", "ckpt.pt", "-o", ".", "--force"])
    assert result.exit_code == 1
    assert f"error: output {tmp_path}: is the current directory" in result.output
    assert "Traceback" not in result.output
    assert ckpt.read_bytes() == tiny_ckpt.read_bytes()


def test_force_refuses_a_bundle_that_holds_an_input(tmp_path):
    bundle = make_bundle_like(tmp_path / "bundle", "old")
    ckpt = bundle / "ckpt.pt"
    ckpt.write_bytes(b"weights")
    with pytest.raises(OutputDirError, match=r"contains the checkpoint .*ckpt\.pt\); refusing to write the bundle"):
        check_output_dir(bundle, True, [("the checkpoint", ckpt)])
    with pytest.raises(OutputDirError, match=r"expected a directory path, found a file"):
        check_output_dir(ckpt, True, [("the checkpoint", ckpt)])


def test_an_ancestor_of_the_current_directory_is_refused(tmp_path, monkeypatch):
    outer = make_bundle_like(tmp_path / "outer", "old")
    inner = outer / "inner"
    inner.mkdir()
    monkeypatch.chdir(inner)
    with pytest.raises(OutputDirError, match="contains the current directory"):
        check_output_dir(Path(".."), True)


def test_dot_dot_is_resolved_so_staging_never_lands_inside_the_target(tmp_path, monkeypatch):
    target = make_bundle_like(tmp_path / "b", "old")
    sub = tmp_path / "elsewhere"
    sub.mkdir()
    monkeypatch.chdir(sub)
    built = staging(Path("../b"))
    assert built.parent == tmp_path and not built.is_relative_to(target)
    built.rmdir()


def test_a_symlinked_target_is_refused(tmp_path):
    real = make_bundle_like(tmp_path / "real", "old")
    link = tmp_path / "link"
    link.symlink_to(real)
    with pytest.raises(OutputDirError, match="is a symbolic link"):
        check_output_dir(link, True)


# --- the swap --------------------------------------------------------------------------------------
def test_swap_in_replaces_the_whole_directory(tmp_path):
    target = make_bundle_like(tmp_path / "b", "old")
    built = staging(target)
    (built / "marker").write_text("new")
    swap_in(built, target)
    assert (target / "marker").read_text() == "new" and not (target / "manifest.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]


def test_a_failed_swap_puts_the_old_directory_back(tmp_path, monkeypatch):
    target = make_bundle_like(tmp_path / "b", "old")
    built = staging(target)
    real_rename = os.rename

    def rename(src, dst):
        if Path(src) == built:
            raise OSError(28, "No space left on device")
        return real_rename(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OutputDirError, match="could not move the new directory into place"):
        swap_in(built, target)
    assert (target / "marker").read_text() == "old"


# --- leftovers of earlier runs ---------------------------------------------------------------------
def dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def test_stale_staging_of_a_dead_process_is_removed_and_a_live_ones_kept(tmp_path):
    host = socket.gethostname()
    dead = tmp_path / f".b.partial-{host}-{dead_pid()}-0000aaaa"
    live = tmp_path / f".b.partial-{host}-{os.getppid()}-0000bbbb"
    other_host = tmp_path / f".b.partial-elsewhere-{dead_pid()}-0000cccc"
    unrelated = tmp_path / ".c.partial-x"
    for path in (dead, live, other_host, unrelated):
        path.mkdir()
    done = remove_stale(tmp_path / "b")
    assert len(done) == 1 and "removed" in done[0]
    assert not dead.exists() and live.exists() and other_host.exists() and unrelated.exists()


def test_a_crashed_swaps_old_bundle_is_restored_when_the_target_is_missing(tmp_path):
    aside = make_bundle_like(tmp_path / f".b.old-{socket.gethostname()}-{dead_pid()}-0000aaaa", "old")
    done = remove_stale(tmp_path / "b")
    assert done[0].startswith(f"restored {tmp_path / 'b'}")
    assert (tmp_path / "b" / "marker").read_text() == "old" and not aside.exists()


def export_in_a_child_until_it_stages(ckpt: Path, out: Path) -> tuple[subprocess.Popen, Path]:
    """An export running in a child process, once its staging directory beside `out` exists."""
    code = textwrap.dedent(f"""
        from rtvla_edge.exporters.bundle import export_bundle
        export_bundle({str(ckpt)!r}, {str(out)!r}, samples=1)
    """)
    repo = Path(__file__).resolve().parents[1]
    child = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(repo)},
                             stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not (staged := [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.partial-")]):
        assert child.poll() is None, child.stderr.read().decode()
        assert time.monotonic() < deadline, "the export never created its staging directory"
        time.sleep(0.05)
    time.sleep(0.5)  # inside the export, past the staging mkdir
    return child, staged[0]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_export_removes_the_staging_directory(tmp_path, tiny_ckpt, signum):
    """SIGTERM (systemd, docker, CI) must clean up as SIGINT does: the child exports, and is signalled
    once its staging directory exists."""
    child, _ = export_in_a_child_until_it_stages(tiny_ckpt, tmp_path / "bundle")
    child.send_signal(signum)
    returncode = child.wait(timeout=120)
    # SIGTERM: SystemExit(128 + 15); SIGINT: Python re-raises the signal after KeyboardInterrupt unwinds.
    assert returncode == (128 + signum if signum == signal.SIGTERM else -signum)
    assert list(tmp_path.iterdir()) == []


def test_a_sigkilled_exports_staging_directory_is_removed_by_the_next_export(tmp_path, tiny_ckpt):
    """SIGKILL cannot be caught: the staging directory stays, named with the dead pid, and the next
    export into the same place removes it (remove_stale) before it builds its own."""
    out = tmp_path / "bundle"
    child, staged = export_in_a_child_until_it_stages(tiny_ckpt, out)
    child.send_signal(signal.SIGKILL)
    assert child.wait(timeout=60) == -signal.SIGKILL  # reaped: its pid is dead, not a zombie
    assert [p.name for p in tmp_path.iterdir()] == [staged.name]  # left behind, nothing published
    lines = []
    export_bundle(tiny_ckpt, out, samples=1, progress=lines.append)
    assert f"removed {staged}, left by a run that ended (pid {child.pid})" in lines
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"] and is_bundle_dir(out)


def test_is_bundle_dir_reads_only_our_format_tag(tmp_path):
    assert is_bundle_dir(make_bundle_like(tmp_path / "ours", "x"))
    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.json").write_text(json.dumps({"format": "someone-else"}))
    assert not is_bundle_dir(other)
    (other / "manifest.json").write_text("[" * 100_000)  # deep nesting: not ours, no RecursionError
    assert not is_bundle_dir(other)


def test_check_target_is_the_guard_other_writers_use(tmp_path):
    folder = tmp_path / "f"
    folder.mkdir()
    (folder / "a").write_text("a")
    with pytest.raises(OutputDirError, match="pass --force to replace a log"):
        check_target(folder, force=False, is_ours=lambda p: True, kind="log")
