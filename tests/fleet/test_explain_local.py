"""The fleet explain job on the local engine: same rows as `explain_log`, resumable, failures recorded."""

from __future__ import annotations

import shutil
import sys

import pytest
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, EXIT_USAGE, main
from rtvla_edge.core.errors import EngineUnavailableError, FleetError, ResultsFileError
from rtvla_edge.fleet import EngineOptions, ResultsFile, explain_logs
from rtvla_edge.offline.explain import explain_log
from tests.fleet.conftest import MAX_TOKENS, assert_same_rows, read_rows

LOCAL = EngineOptions(engine="local", threads=1, batch_size=2)


@pytest.fixture(scope="module")
def full_run(fleet_logs, tiny_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "results.jsonl"
    summary = explain_logs(fleet_logs, tiny_bundle, out, engine=LOCAL, max_new_tokens=MAX_TOKENS)
    return summary, read_rows(out)


def test_rows_are_what_explain_log_gives_each_frame(full_run, fleet_logs, tiny_bundle):
    summary, rows = full_run
    assert (summary.done, summary.skipped, summary.failed, summary.frames) == (8, 0, 0, 8)
    single = explain_log(fleet_logs[0], tiny_bundle, max_new_tokens=MAX_TOKENS)
    mine = sorted((r for r in rows if r["log"] == str(fleet_logs[0])), key=lambda r: r["frame_index"])
    assert [r["frame_id"] for r in mine] == [e.frame_id for e in single] == [0, 10, 20]
    assert [r["tokens"] for r in mine] == [e.explanation.tokens for e in single]
    assert [r["text"] for r in mine] == [e.explanation.text for e in single]
    assert [r["replay_error_m"] for r in mine] == [e.replay_error_m for e in single]
    assert len({r["log_sha256"] for r in rows}) == 3 and len({r["bundle_manifest_sha256"] for r in rows}) == 1


def test_a_rerun_skips_every_done_frame_and_writes_nothing(full_run, fleet_logs, tiny_bundle, tmp_path):
    out = tmp_path / "results.jsonl"
    shutil.copy(full_run[0].results, out)
    again = explain_logs(fleet_logs, tiny_bundle, out, engine=LOCAL, max_new_tokens=MAX_TOKENS)
    assert (again.done, again.skipped, again.failed) == (0, 8, 0)
    assert read_rows(out) == full_run[1]


def test_an_interrupted_run_resumes_with_only_the_rest(full_run, fleet_logs, tiny_bundle, tmp_path):
    out = tmp_path / "results.jsonl"

    def stop(rows):
        raise KeyboardInterrupt  # after the first batch (2 rows) is on disk

    with pytest.raises(KeyboardInterrupt):
        explain_logs(fleet_logs, tiny_bundle, out, engine=LOCAL, max_new_tokens=MAX_TOKENS, on_rows=stop)
    assert len(read_rows(out)) == 2
    with open(out, "a") as f:
        f.write('{"format": "rtvla-edge/explain-row", "key": "torn')  # a write cut by a crash
    rest = explain_logs(fleet_logs, tiny_bundle, out, engine=LOCAL, max_new_tokens=MAX_TOKENS)
    assert (rest.done, rest.skipped, rest.failed) == (6, 2, 0)
    assert rest.repaired_bytes > 0
    assert_same_rows(read_rows(out), full_run[1])


def test_a_failing_frame_records_its_error_and_the_run_goes_on(fleet_logs, tiny_bundle, tmp_path):
    log = shutil.copytree(fleet_logs[1], tmp_path / "log")
    (log / "frames" / "000001.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "results.jsonl"
    summary = explain_logs([log, fleet_logs[0]], tiny_bundle, out, engine=LOCAL, max_new_tokens=MAX_TOKENS)
    assert (summary.done, summary.failed) == (4, 1)
    failed = [r for r in read_rows(out) if r["status"] == "failed"]
    assert [r["frame_id"] for r in failed] == [10]
    assert failed[0]["error"].startswith("LogFormatError: ") and "is not a readable JPEG image" in failed[0]["error"]
    # A rerun keeps the failure; --retry-failed runs it again (and it fails again, once).
    assert explain_logs([log], tiny_bundle, out, engine=LOCAL, max_new_tokens=MAX_TOKENS).skipped == 2
    retried = explain_logs([log], tiny_bundle, out, engine=LOCAL, max_new_tokens=MAX_TOKENS, retry_failed=True)
    assert (retried.retried_failed, retried.failed, retried.skipped) == (1, 1, 1)
    assert len(read_rows(out)) == 5


def test_a_frame_changed_after_planning_fails_with_both_hashes(fleet_logs, tiny_bundle, tmp_path):
    from rtvla_edge.fleet.explainer import FrameExplainer
    from rtvla_edge.fleet.logs import bundle_manifest_sha256, frame_item, plan_log

    log = shutil.copytree(fleet_logs[1], tmp_path / "log")
    item = frame_item(plan_log(log), 0)
    shutil.copy(log / "frames" / "000001.jpg", log / "frames" / "000000.jpg")
    worker = FrameExplainer(bundle=str(tiny_bundle), bundle_sha256=bundle_manifest_sha256(tiny_bundle), threads=1)
    row = worker.explain(item)
    assert row["status"] == "failed" and "the log changed or differs per node" in row["error"]


def test_results_files_it_did_not_write_or_that_another_run_holds_are_refused(fleet_logs, tiny_bundle, tmp_path):
    foreign = tmp_path / "notes.jsonl"
    foreign.write_text('{"hello": 1}\n')
    with pytest.raises(ResultsFileError, match=r"line 1 is not a rtvla-edge/explain-row row .*refusing to append"):
        explain_logs(fleet_logs, tiny_bundle, foreign, engine=LOCAL)
    assert foreign.read_text() == '{"hello": 1}\n'
    out = tmp_path / "results.jsonl"
    with ResultsFile(out):
        with pytest.raises(ResultsFileError, match="another run is writing it"):
            explain_logs(fleet_logs, tiny_bundle, out, engine=LOCAL)


def test_engine_options_are_checked(fleet_logs, tiny_bundle, tmp_path):
    with pytest.raises(FleetError, match=r"--workers 2: the local engine runs one worker in this process"):
        explain_logs(fleet_logs, tiny_bundle, tmp_path / "r.jsonl", engine=EngineOptions(workers=2))


def test_cli_fleet_form(fleet_logs, tiny_bundle, tmp_path, monkeypatch):
    out = tmp_path / "r.jsonl"
    args = ["explain", *map(str, fleet_logs[:2]), "--bundle", str(tiny_bundle), "--max-tokens", str(MAX_TOKENS)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == EXIT_USAGE and "give --out results.jsonl" in result.output
    result = CliRunner().invoke(main, [*args, "--out", str(out)])
    assert result.exit_code == EXIT_OK, result.output
    assert "explain: 5 done, 0 skipped" in result.stdout and len(read_rows(out)) == 5
    # Without Ray installed, --engine ray is one clean line saying how to get it.
    monkeypatch.setitem(sys.modules, "ray", None)
    result = CliRunner().invoke(main, [*args, "--out", str(out), "--engine", "ray"])
    assert result.exit_code == EXIT_ERROR
    assert 'error: --engine ray needs Ray Data, which is not installed here' in result.output
    assert 'pip install "rtvla-edge[fleet]"' in result.output
    with pytest.raises(EngineUnavailableError):
        from rtvla_edge.fleet.engine import import_ray
        import_ray()


def test_the_explain_job_runs_without_torch(fleet_logs, tiny_bundle, tmp_path):
    """A node that only explains needs the runtime install (no torch, no onnx), as a vehicle image."""
    import subprocess
    import textwrap
    from pathlib import Path

    script = textwrap.dedent("""
        import importlib.abc, sys

        class Blocker(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in {"torch", "onnx", "onnxscript", "timm", "torchvision", "ray"}:
                    raise ModuleNotFoundError(f"No module named {name!r} (blocked)")

        sys.meta_path.insert(0, Blocker())
        from rtvla_edge.fleet import EngineOptions, explain_logs
        summary = explain_logs(sys.argv[3:], sys.argv[1], sys.argv[2], engine=EngineOptions(threads=1), max_new_tokens=2)
        print(summary.done)
    """)
    done = subprocess.run([sys.executable, "-c", script, str(tiny_bundle), str(tmp_path / "r.jsonl"),
                           str(fleet_logs[1])], cwd=Path(__file__).resolve().parents[2], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["2"]


def test_frames_that_a_log_lacks_name_the_log(fleet_logs, tiny_bundle, tmp_path):
    from rtvla_edge.core.errors import InputError

    with pytest.raises(InputError, match=r"log1: --frames: no logged frame has id 20 \(the log holds frames 0-10\)"):
        explain_logs(fleet_logs, tiny_bundle, tmp_path / "r.jsonl", engine=LOCAL, frames=[(20, 20)])
    assert not (tmp_path / "r.jsonl").exists()


def test_a_results_line_past_its_bound_or_not_a_row_is_refused_without_reading_the_rest(tmp_path):
    from rtvla_edge.fleet.results import MAX_ROW_BYTES

    out = tmp_path / "results.jsonl"
    out.write_bytes(b"x" * (MAX_ROW_BYTES + 1) + b"\n")
    with pytest.raises(ResultsFileError, match=rf"^--out {out}: line 1 is longer than 1,048,576 bytes$"):
        ResultsFile(out)
    out.write_text('{"format": "rtvla-edge/explain-row", "key": "k", "status": "done"}\n')
    with pytest.raises(ResultsFileError, match=r"line 1 is not a rtvla-edge/explain-row row \(the line field 'status': "
                                               r"expected one of \['ok', 'failed'\], found \"done\"\); refusing"):
        ResultsFile(out)
    out.write_text("[" * 100_000 + "\n")
    with pytest.raises(ResultsFileError, match=r"line 1 is not a .* row \(the line nests too deeply to be a "
                                               r"result row"):
        ResultsFile(out)
