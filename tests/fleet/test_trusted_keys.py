"""`--trusted-key` on the commands that run a bundle (drive, explain, the fleet job): a bundle that
the given key did not sign is refused before any frame runs and before any output exists; fleet
workers check the signature with the keys the driver read, not with key files of their own."""

from __future__ import annotations

import cv2
import pytest
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, main
from rtvla_edge.core.errors import SignatureError
from rtvla_edge.core.scenes import synthetic_frame
from rtvla_edge.fleet.engine import EngineOptions
from rtvla_edge.fleet.explain_logs import explain_logs
from rtvla_edge.fleet.explainer import FrameExplainer
from rtvla_edge.fleet.logs import bundle_manifest_sha256
from tests.fleet.conftest import MAX_TOKENS, read_rows

pytest.importorskip("cryptography", reason="signed bundles need the `sign` extra (in the test extra)")
from cryptography.hazmat.primitives.asymmetric import ed25519  # noqa: E402

from rtvla_edge.runtime.signature import raw_public_keys  # noqa: E402


def test_the_fleet_job_checks_the_signature_before_any_work(fleet_logs, bundle_copy, keys, tmp_path):
    out = tmp_path / "r.jsonl"
    with pytest.raises(SignatureError, match=r"unsigned \(no manifest\.sig\), and trusted keys .* refusing it"):
        explain_logs(fleet_logs[:1], bundle_copy, out, engine=EngineOptions(), max_new_tokens=MAX_TOKENS,
                     trusted_keys=[keys[1]])
    assert not out.exists()


def test_the_fleet_job_runs_a_signed_bundle_and_hands_workers_the_keys(fleet_logs, signed_bundle, keys, tmp_path):
    out = tmp_path / "r.jsonl"
    summary = explain_logs(fleet_logs[:1], signed_bundle, out, engine=EngineOptions(), max_new_tokens=MAX_TOKENS,
                           trusted_keys=[keys[1]])
    assert summary.done == 3 and [row["status"] for row in read_rows(out)] == ["ok"] * 3
    # A worker takes the keys as raw bytes (no key file on its node) and checks the signature itself.
    worker = FrameExplainer(bundle=str(signed_bundle), bundle_sha256=bundle_manifest_sha256(signed_bundle),
                            trusted_keys=raw_public_keys(keys[1]))
    assert worker.runner.bundle.signed_by == keys[2]
    stranger = raw_public_keys(ed25519.Ed25519PrivateKey.generate().public_key())
    with pytest.raises(SignatureError, match="does not verify with any trusted key"):
        FrameExplainer(bundle=str(signed_bundle), bundle_sha256=bundle_manifest_sha256(signed_bundle),
                       trusted_keys=stranger)


def test_drive_and_explain_take_trusted_keys(fleet_logs, bundle_copy, keys, tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "000.png"), synthetic_frame(0, width=256, height=128))
    jsonl = tmp_path / "plans.jsonl"
    drive = ["drive", str(frames), "--bundle", str(bundle_copy), "--jsonl", str(jsonl), "--trusted-key", str(keys[1])]
    explain = ["explain", str(fleet_logs[0]), "--bundle", str(bundle_copy), "--max-tokens", str(MAX_TOKENS),
               "--trusted-key", str(keys[1])]
    for args in (drive, explain):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == EXIT_ERROR, result.output
        assert f"error: bundle {bundle_copy}: unsigned (no manifest.sig), and trusted keys ['{keys[2]}'] were " \
               "given; refusing it" in result.output
    assert not jsonl.exists()
    from rtvla_edge.signing import sign_bundle

    sign_bundle(bundle_copy, keys[0])
    for args in (drive, explain):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == EXIT_OK, result.output
    assert len(read_rows(jsonl)) == 1
