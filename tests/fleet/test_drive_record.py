"""`drive --record`: a recorder dump from any footage, which `explain` replays exactly."""

from __future__ import annotations

import cv2
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, main
from rtvla_edge.core.scenes import synthetic_frame
from rtvla_edge.offline.explain import explain_log
from rtvla_edge.runtime.log_reader import load_log


def test_drive_record_writes_a_log_that_explain_replays_exactly(tiny_bundle, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:03d}.png"), synthetic_frame(i, width=224, height=112))
    log = tmp_path / "log"
    args = ["drive", str(folder), "--bundle", str(tiny_bundle), "--record", str(log), "--record-max-frames", "2"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == EXIT_OK, result.output
    assert f"wrote {log} (its first 1 frames dropped: --record-max-frames)" in result.stderr
    entries = load_log(log).entries
    assert [e.frame_id for e in entries] == [1, 2] and entries[0].plan["source"] == "001.png"
    assert [e.replay_error_m for e in explain_log(log, tiny_bundle, max_new_tokens=2)] == [0.0, 0.0]
    again = CliRunner().invoke(main, args)
    assert again.exit_code == EXIT_ERROR
    assert f"error: --record {log}: exists and is not an empty directory; a log is never overwritten" in again.output
