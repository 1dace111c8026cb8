"""Ops and ergonomics: seeds in torch's range, --debug on either side of the command, only opsets that
export, checkpoints that honour the umask."""

from __future__ import annotations

import os

import pytest
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_USAGE, EXPORT_OPSETS, main
from rtvla_edge.core.errors import CheckpointNotFoundError, ConfigError, ExportError
from rtvla_edge.exporters.bundle import export_bundle
from rtvla_edge.exporters.manifest import OPSETS
from rtvla_edge.models.checkpoint import init_checkpoint


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.mark.parametrize("seed", [2**64, -1, 10**30])
def test_a_seed_outside_64_bits_is_a_usage_error(tmp_path, seed):
    result = run("init", "--profile", "rtvla-tiny", "-o", tmp_path / "x.pt", "--seed", seed)
    assert result.exit_code == EXIT_USAGE
    assert "Invalid value for '--seed'" in result.output and "Traceback" not in result.output
    with pytest.raises(ConfigError, match=r"seed: expected an int in \[0, 2\*\*64\), what torch.manual_seed takes"):
        init_checkpoint("rtvla-tiny", tmp_path / "y.pt", seed=seed)
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "y.pt").exists()


@pytest.mark.parametrize("command", [["distill-data", "--synthetic", "1", "-o", "d"],
                                     ["distill", "--teacher", "t.pt", "--data", "d", "-o", "s.pt"]])
def test_other_seeds_have_the_same_range(command):
    assert run(*command, "--seed", 2**64).exit_code == EXIT_USAGE


def test_debug_works_after_the_command_name_too(tmp_path):
    for args in (["--debug", "info", tmp_path / "absent.pt"], ["info", tmp_path / "absent.pt", "--debug"],
                 ["info", "--debug", tmp_path / "absent.pt"]):
        result = run(*args)
        assert result.exit_code == 1 and isinstance(result.exception, CheckpointNotFoundError), args
    plain = run("info", tmp_path / "absent.pt")
    assert plain.exit_code == 1 and "error: checkpoint" in plain.stderr and plain.exception.__class__ is SystemExit


def test_only_opsets_that_export_are_offered(tmp_path, tiny_ckpt):
    assert EXPORT_OPSETS == OPSETS  # the CLI's list is the library's
    result = run("export", tiny_ckpt, "-o", tmp_path / "b", "--opset", "17")
    assert result.exit_code == EXIT_USAGE and "'17' is not one of '18', '19', '20', '21', '22', '23'" in result.output
    with pytest.raises(ExportError, match=r"opset: expected one of \[18, 19, 20, 21, 22, 23\].*found 17"):
        export_bundle(tiny_ckpt, tmp_path / "b", opset=17)
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("RTVLA_OPSET_SWEEP") != "1",
                    reason="exports both tiny models at every offered opset (~3 min); RTVLA_OPSET_SWEEP=1 runs it")
@pytest.mark.parametrize("profile", ["rtvla-tiny", "simlingo-tiny"])
@pytest.mark.parametrize("opset", OPSETS)
def test_every_offered_opset_exports_and_passes_parity(tmp_path, profile, opset):
    ckpt = tmp_path / "ckpt.pt"
    init_checkpoint(profile, ckpt, seed=0)
    assert export_bundle(ckpt, tmp_path / "b", opset=opset, samples=1, parity_tokens=4).report.passed


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_checkpoints_honour_the_umask(tmp_path, umask, mode):
    previous = os.umask(umask)
    try:
        init_checkpoint("rtvla-tiny", tmp_path / "c.pt", seed=0)
    finally:
        os.umask(previous)
    assert (tmp_path / "c.pt").stat().st_mode & 0o777 == mode
