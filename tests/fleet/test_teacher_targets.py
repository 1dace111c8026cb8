"""Stored teacher targets: the same first-step losses as the live teacher, bound to their teacher and data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, main
from rtvla_edge.core.errors import TeacherTargetsError
from rtvla_edge.distill.losses import kl_loss, sparse_kl_loss
from rtvla_edge.distill.schedule import TrainOptions
from rtvla_edge.distill.targets import TeacherTargets
from rtvla_edge.distill.trainer import distill_files
from rtvla_edge.fleet import EngineOptions
from rtvla_edge.fleet.teacher_targets import teacher_targets
from rtvla_edge.models.checkpoint import init_checkpoint

VOCAB = 151_655  # the tiny profiles keep SimLingo's vocabulary
LOCAL = EngineOptions(threads=1, batch_size=2)


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("targets")
    for name, seed in (("data", 0), ("other-data", 1)):
        result = run("distill-data", "--synthetic", 4, "-o", root / name, "--student-profile", "rtvla-tiny",
                     "--teacher-profile", "simlingo-tiny", "--seed", seed)
        assert result.exit_code == EXIT_OK, result.output
    init_checkpoint("simlingo-tiny", root / "teacher.pt", seed=1)
    init_checkpoint("simlingo-tiny", root / "other-teacher.pt", seed=2)
    # Whole rows (k = the vocabulary), so that stage 2's KL is the full one; 4 samples, ~35 MB.
    teacher_targets(root / "teacher.pt", root / "data", root / "full", "rtvla-tiny", engine=LOCAL, top_k=VOCAB)
    return root


def first_step(workspace, tmp_path, stage, targets):
    tmp_path.mkdir()
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = distill_files(workspace / "teacher.pt", "rtvla-tiny", workspace / "data", tmp_path / f"{stage}.pt",
                               stage, TrainOptions(steps=1, batch=3, seed=0), teacher_targets=targets)
    finally:
        torch.set_num_threads(before)
    record = result.history[0]
    return record.loss, record.terms


@pytest.mark.parametrize("stage", ["1", "2"])
def test_cached_targets_give_the_live_teachers_first_step_losses(workspace, tmp_path, stage):
    live_loss, live_terms = first_step(workspace, tmp_path / "live", stage, None)
    cached_loss, cached_terms = first_step(workspace, tmp_path / "cached", stage, workspace / "full")
    assert cached_terms.keys() == live_terms.keys()
    # The teacher ran on batches of 2 (distill-data) and of 3 (the step). Measured (torch 2.13 CPU,
    # one thread): stage 1's terms and both totals bit-identical, stage 2's KL 8e-6 relative on the AMX
    # Xeon and 1.9e-5 on the AVX2 EPYC, since it sums the same 151,655 x 7 terms in another order
    # (sorted by teacher logit; float32 summation over ~1e6 terms drifts by ~sqrt(N) ulps). The
    # tolerance allows that rounding on either CPU, with 5x headroom over the larger.
    for name in live_terms:
        assert cached_terms[name] == pytest.approx(live_terms[name], rel=1e-4, abs=1e-7), name
    assert cached_loss == pytest.approx(live_loss, rel=1e-5)


def test_the_index_binds_targets_to_teacher_data_student_and_temperature(workspace):
    index = TeacherTargets(workspace / "full").index
    assert index["top_k"] == VOCAB and index["student_visual_tokens"] == 32 and index["temperature"] == 1.0
    assert index["kept_mass"]["min"] == pytest.approx(1.0, abs=1e-4)  # whole rows keep all the mass
    sample = TeacherTargets(workspace / "full")[0]
    assert sample["teacher_visual"].shape == (32, 32) and sample["teacher_queries"].shape == (30, 32)


@pytest.mark.parametrize("change, message", [
    ({"teacher": "other-teacher.pt"}, r"were made by another teacher \(sha256 [0-9a-f]{16}\.\.\.\), not .*other-teacher.pt"),
    ({"data": "other-data"}, r"were made from other data \(sha256 [0-9a-f]{16}\.\.\.\), not .*other-data"),
    ({"weight": "temperature=2"}, r"were made at KL temperature 1.0, this run uses 2.0"),
])
def test_targets_from_another_teacher_or_data_are_refused(workspace, tmp_path, change, message):
    args = ["distill", "--teacher", workspace / change.get("teacher", "teacher.pt"), "--student-profile", "rtvla-tiny",
            "--data", workspace / change.get("data", "data"), "-o", tmp_path / "s.pt", "--steps", 1, "--batch", 2,
            "--stage", "1", "--teacher-targets", workspace / "full"]
    if "weight" in change:
        args += ["--weight", change["weight"]]
    result = run(*args)
    assert result.exit_code == EXIT_ERROR
    assert result.output.startswith("error: teacher targets ")
    import re
    assert re.search(message, result.output), result.output
    assert not (tmp_path / "s.pt").exists()
    with pytest.raises(TeacherTargetsError):
        TeacherTargets(tmp_path)  # no index.json


def test_top_k_targets_on_the_cli_keep_the_kl_exact_on_their_support(workspace, tmp_path):
    result = run("distill-data", "--teacher", workspace / "teacher.pt", "--data", workspace / "data",
                 "--teacher-targets", tmp_path / "top8", "--student-profile", "rtvla-tiny", "--top-k", 8, "--json")
    assert result.exit_code == EXIT_OK, result.output
    summary = json.loads(result.stdout)
    assert summary["top_k"] == 8 and 0 < summary["kept_mass"]["min"] <= summary["kept_mass"]["mean"] < 1
    top, full = TeacherTargets(tmp_path / "top8")[1], TeacherTargets(workspace / "full")[1]
    assert np.array_equal(top["teacher_answer_ids"], full["teacher_answer_ids"][..., :8])
    assert np.array_equal(top["teacher_answer_lse"], full["teacher_answer_lse"])
    again = run("distill-data", "--teacher", workspace / "teacher.pt", "--data", workspace / "data",
                "--teacher-targets", tmp_path / "top8", "--student-profile", "rtvla-tiny")
    assert again.exit_code == EXIT_ERROR and "expected a new or empty directory" in again.output


def test_sparse_kl_is_the_full_kl_on_whole_rows_and_its_kept_terms_on_top_k():
    generator = torch.Generator().manual_seed(0)
    student, teacher = torch.randn(5, 50, generator=generator), 3 * torch.randn(5, 50, generator=generator)
    tau = 2.0
    lse = torch.logsumexp(teacher / tau, dim=-1)
    order = teacher.argsort(dim=-1, descending=True)
    whole = sparse_kl_loss(student, order, teacher.gather(1, order), lse, tau)
    assert float(whole) == pytest.approx(float(kl_loss(student, teacher, tau)), rel=1e-6)
    k = 7
    kept = sparse_kl_loss(student, order[:, :k], teacher.gather(1, order[:, :k]), lse, tau)
    p_t = torch.softmax(teacher / tau, -1).gather(1, order[:, :k])
    log_p_s = torch.log_softmax(student / tau, -1).gather(1, order[:, :k])
    expected = tau ** 2 * (p_t * (p_t.log() - log_p_s)).sum() / 5
    assert float(kept) == pytest.approx(float(expected), rel=1e-6)
