"""The command line: init, profiles, info; exit codes 0/1/2/3; --json parses; errors are one clean line."""

from __future__ import annotations

import json

import click
import pytest
import torch
from click.testing import CliRunner

import rtvla_edge
from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, EXIT_PARITY, EXIT_USAGE, main
from rtvla_edge.core.errors import CheckpointNotFoundError, ParityError
from rtvla_edge.core.profiles import builtin_profile_names


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "tiny.pt"
    result = CliRunner().invoke(main, ["init", "--profile", "rtvla-tiny", "-o", str(path), "--seed", "3"])
    assert result.exit_code == EXIT_OK, result.output
    return path


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_exit_code_constants():
    assert (EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_PARITY) == (0, 1, 2, 3)


def test_init_writes_an_untrained_checkpoint(ckpt):
    from rtvla_edge.models.checkpoint import load_checkpoint

    meta = load_checkpoint(ckpt).metadata
    assert meta["trained"] is False and meta["seed"] == 3 and meta["profile"] == "rtvla-tiny"


def test_init_summary_and_json(tmp_path):
    result = run("init", "--profile", "rtvla-tiny", "-o", tmp_path / "a.pt")
    assert result.exit_code == EXIT_OK
    assert result.stdout.startswith(f"wrote {tmp_path / 'a.pt'}: rtvla-tiny (student)")
    assert "seed 0" in result.stdout and len(result.stdout.strip().splitlines()) == 1
    result = run("init", "--profile", "simlingo-tiny", "-o", tmp_path / "b.pt", "--seed", "5", "--json")
    assert result.exit_code == EXIT_OK
    data = json.loads(result.stdout)
    assert data["kind"] == "teacher" and data["seed"] == 5 and data["trained"] is False
    assert data["parameters"] > 1_000_000


def test_init_refuses_to_overwrite(ckpt):
    before = ckpt.read_bytes()
    result = run("init", "--profile", "rtvla-tiny", "-o", ckpt)
    assert result.exit_code == EXIT_ERROR
    assert result.stderr.startswith("error: checkpoint ") and "--force" in result.stderr
    assert "Traceback" not in result.output and result.stdout == ""
    assert ckpt.read_bytes() == before


def test_init_force_replaces(tmp_path):
    path = tmp_path / "c.pt"
    assert run("init", "--profile", "rtvla-tiny", "-o", path, "--seed", "1").exit_code == EXIT_OK
    first = path.read_bytes()
    assert run("init", "--profile", "rtvla-tiny", "-o", path, "--seed", "2", "--force").exit_code == EXIT_OK
    assert path.read_bytes() != first


@pytest.mark.parametrize("args", [
    ["init", "-o", "x.pt"],  # missing --profile
    ["init", "--profile", "rtvla-tiny"],  # missing -o
    ["init", "--profile", "rtvla-tiny", "-o", "x.pt", "--seed", "many"],
    ["info"],  # missing argument
    ["no-such-command"],
])
def test_usage_errors_exit_2(tmp_path, args, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = run(*args)
    assert result.exit_code == EXIT_USAGE, result.output
    assert not (tmp_path / "x.pt").exists()


def test_unknown_profile_exits_1(tmp_path):
    result = run("init", "--profile", "rtvla-huge", "-o", tmp_path / "x.pt")
    assert result.exit_code == EXIT_ERROR
    assert "error: unknown profile 'rtvla-huge'" in result.stderr
    assert not (tmp_path / "x.pt").exists()


def test_profiles_table():
    result = run("profiles")
    assert result.exit_code == EXIT_OK
    lines = result.stdout.strip().splitlines()
    assert lines[0].split()[:2] == ["name", "kind"] and "driving GFLOPs/frame" in lines[0]
    assert [line.split()[0] for line in lines[2:]] == builtin_profile_names()


def test_profiles_json():
    result = run("profiles", "--json")
    assert result.exit_code == EXIT_OK
    rows = {r["name"]: r for r in json.loads(result.stdout)}
    assert sorted(rows) == builtin_profile_names()
    assert rows["simlingo"]["parameters"] > 20 * rows["rtvla-tiny"]["parameters"]
    driving = {name: row["driving_gflops"] for name, row in rows.items()}
    assert driving["simlingo"] > driving["rtvla-small"] > driving["rtvla-tiny"] > 0


def test_info(ckpt):
    from rtvla_edge.models.checkpoint import load_checkpoint
    from rtvla_edge.models.stats import count_parameters

    params = count_parameters(load_checkpoint(ckpt).model)
    result = run("info", ckpt)
    assert result.exit_code == EXIT_OK
    assert f"({params:,})" in result.stdout and "rtvla-edge format" in result.stdout
    assert "trained" in result.stdout and "EVA-02 64 wide" in result.stdout
    data = json.loads(run("info", ckpt, "--json").stdout)
    assert data["parameters"] == params and data["kind"] == "student"
    assert data["metadata"]["seed"] == 3 and data["config"]["vision"]["width"] == 64


def test_info_bare_state_dict_needs_profile(ckpt, tmp_path):
    from rtvla_edge.models.checkpoint import load_checkpoint

    path = tmp_path / "bare.pt"
    torch.save(load_checkpoint(ckpt).model.state_dict(), path)
    result = run("info", path)
    assert result.exit_code == EXIT_ERROR and "--profile" in result.stderr and "bare.pt" in result.stderr
    result = run("info", path, "--profile", "rtvla-tiny", "--json")
    assert result.exit_code == EXIT_OK and json.loads(result.stdout)["source_format"] == "state_dict"


@pytest.mark.parametrize("content, found", [(b"hello world\n", "expected a torch archive"), (b"", "0 bytes")])
def test_info_bad_checkpoint_exits_1(tmp_path, content, found):
    path = tmp_path / "bad.pt"
    path.write_bytes(content)
    result = run("info", path)
    assert result.exit_code == EXIT_ERROR
    assert result.stderr.startswith("error: checkpoint ") and "bad.pt" in result.stderr and found in result.stderr
    assert result.stdout == "" and "Traceback" not in result.output


def test_info_missing_file_exits_1(tmp_path):
    result = run("info", tmp_path / "absent.pt")
    assert result.exit_code == EXIT_ERROR and "no such file" in result.stderr


def test_debug_shows_the_exception(tmp_path):
    result = run("--debug", "info", tmp_path / "absent.pt")
    assert result.exit_code == 1
    assert isinstance(result.exception, CheckpointNotFoundError)
    assert "error: " not in result.stderr


def test_parity_error_exits_3():
    @click.command("fake-validate")
    def fake_validate():
        """Fail parity on purpose."""
        raise ParityError("path: max abs error 0.5 > atol 1e-4")

    main.add_command(fake_validate)
    try:
        result = run("fake-validate")
    finally:
        main.commands.pop("fake-validate")
    assert result.exit_code == EXIT_PARITY
    assert result.stderr == "error: path: max abs error 0.5 > atol 1e-4\n"


def test_version_and_help():
    result = run("--version")
    assert result.exit_code == EXIT_OK and rtvla_edge.__version__ in result.stdout
    result = run("--help")
    assert result.exit_code == EXIT_OK
    for name in ("init", "profiles", "info"):
        assert name in result.stdout
        assert main.commands[name].get_short_help_str(), name
