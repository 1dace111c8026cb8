"""The `import` command's front: registration, import order, usage errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, main

ROOT = Path(__file__).resolve().parents[2]


def test_the_command_module_imports_on_its_own():
    # rtvla_edge.cli imports it to register `import`; importing it first must not be a circular import.
    done = subprocess.run([sys.executable, "-c", "import rtvla_edge.cli.interchange"], cwd=ROOT,
                          capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr


def test_import_is_registered_with_its_options():
    result = CliRunner().invoke(main, ["import", "--help"])
    assert result.exit_code == 0
    for option in ("--profile", "--into", "--part", "--seed", "--force", "--json"):
        assert option in result.output


def test_unknown_or_missing_source_is_a_clean_error(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    result = CliRunner().invoke(main, ["import", str(tmp_path / "notes.txt"), "-o", str(tmp_path / "x.pt")])
    assert result.exit_code == EXIT_ERROR
    assert f"error: {tmp_path / 'notes.txt'}: not a format import reads" in result.output
    result = CliRunner().invoke(main, ["import", str(tmp_path / "missing.gguf"), "-o", str(tmp_path / "x.pt")])
    assert result.exit_code == EXIT_ERROR and "no such file or folder" in result.output
    assert not (tmp_path / "x.pt").exists()
