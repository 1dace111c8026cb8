"""`rtvla-edge distill-data` and `rtvla-edge distill`: outputs, progress, resumption, clean errors."""

from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, main
from rtvla_edge.models.checkpoint import init_checkpoint, load_checkpoint


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("distill-cli")
    result = run("distill-data", "--synthetic", 6, "-o", root / "data", "--student-profile", "rtvla-tiny",
                 "--teacher-profile", "simlingo-tiny", "--json")
    assert result.exit_code == EXIT_OK, result.output
    assert json.loads(result.stdout)["samples"] == 6
    init_checkpoint("simlingo-tiny", root / "teacher.pt", seed=1)
    return root


def distill(workspace, output, *extra):
    return run("distill", "--teacher", workspace / "teacher.pt", "--student-profile", "rtvla-tiny",
               "--data", workspace / "data", "-o", output, "--batch", 2, "--lr", "1e-3", "--rollout-tokens", 3, *extra)


def test_distill_writes_a_trained_checkpoint_with_progress_and_resumes_into_stage2(workspace, tmp_path):
    out = tmp_path / "student.pt"
    result = distill(workspace, out, "--stage", "1", "--steps", 2, "--checkpoint-every", 1, "--json")
    assert result.exit_code == EXIT_OK, result.output
    data = json.loads(result.stdout)
    assert data["steps_run"] == 2 and data["last"]["1"]["step"] == 2
    assert {"loss", "gt", "vision", "query", "waypoint"} <= set(data["last"]["1"])
    assert "stage 1 step 2/2: loss" in result.stderr
    meta = load_checkpoint(out).metadata
    assert (meta["trained"], meta["stage"], meta["step"], meta["profile"]) == (True, "1", 2, "rtvla-tiny")
    assert (tmp_path / "student.pt.state").is_file()
    stage1 = load_checkpoint(out).model.state_dict()

    again = distill(workspace, out, "--stage", "1", "--steps", 2)
    assert again.exit_code == EXIT_ERROR and "--resume" in again.stderr

    result = distill(workspace, out, "--stage", "2", "--steps", 2, "--resume")
    assert result.exit_code == EXIT_OK, result.output
    assert result.stdout.startswith(f"wrote {out} after 2 step(s)")
    stage2 = load_checkpoint(out)
    assert (stage2.metadata["stage"], stage2.metadata["step"]) == ("2", 2)
    weights = stage2.model.state_dict()
    assert all(torch.equal(weights[k], stage1[k]) for k in weights if k.startswith(("vision.", "driving.")))
    assert not all(torch.equal(weights[k], stage1[k]) for k in weights if k.startswith("decoder."))


def test_resuming_mid_stage_refuses_changed_trajectory_options(workspace, tmp_path):
    out = tmp_path / "student.pt"
    assert distill(workspace, out, "--stage", "1", "--steps", 1).exit_code == EXIT_OK
    result = distill(workspace, out, "--stage", "1", "--steps", 2, "--resume", "--weight", "gt=0")
    assert result.exit_code == EXIT_ERROR and "weights=" in result.stderr
    assert distill(workspace, out, "--stage", "1", "--steps", 2, "--resume").exit_code == EXIT_OK
    assert load_checkpoint(out).metadata["step"] == 2


@pytest.mark.parametrize("problem, message", [
    ("student-as-teacher", "expected a teacher architecture"),
    ("other-resolution", "the models need"),
    ("bad-weight", "loss weight 'lambda=1'"),
    ("no-state", "training state"),
])
def test_distill_errors_are_one_clean_line(workspace, tmp_path, problem, message):
    out = tmp_path / "student.pt"
    if problem == "student-as-teacher":
        init_checkpoint("rtvla-tiny", tmp_path / "student-teacher.pt")
        result = run("distill", "--teacher", tmp_path / "student-teacher.pt", "--student-profile", "rtvla-tiny",
                     "--data", workspace / "data", "-o", out)
    elif problem == "other-resolution":
        result = run("distill", "--teacher", workspace / "teacher.pt", "--student-profile", "rtvla-small",
                     "--data", workspace / "data", "-o", out)
    elif problem == "bad-weight":
        result = distill(workspace, out, "--weight", "lambda=1")
    else:
        init_checkpoint("rtvla-tiny", out)
        result = distill(workspace, out, "--resume")
    assert result.exit_code == EXIT_ERROR, result.output
    assert result.stderr.startswith("error: ") and message in result.stderr and "Traceback" not in result.output
    assert problem == "no-state" or not out.exists()
