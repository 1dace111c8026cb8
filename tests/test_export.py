"""Export of the tiny student: parity, graph contracts, and every bad input (issue: export and parity)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import pytest
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_PARITY, main
from rtvla_edge.core.errors import (
    BundleIntegrityError,
    CheckpointTruncatedError,
    ImageFolderError,
    OutputDirError,
    ParityError,
)
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.exporters.bundle import export_bundle
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.session import SessionConfig, open_session

from tests.decoder_feeds import decoder_feed

GRAPHS = ("driving.onnx", "resampler.onnx", "decoder.onnx")


def test_tiny_student_passes_fp32_parity_at_atol_1e_4(tiny_export):
    report = tiny_export.report
    assert report.passed
    assert report.tolerance.atol <= 1e-4
    names = {o.name for o in report.outputs}
    assert {"path", "speed_waypoints", "visual_tokens", "latents", "logits"} <= names
    for o in report.outputs:
        assert o.max_abs <= 1e-4, o
    tokens = report.checks["greedy tokens (onnxruntime vs torch)"]
    assert tokens.equal and tokens.compared >= 32
    assert report.checks["greedy tokens (KV cache vs recompute)"].equal


def test_manifest_describes_every_graph_and_file(tiny_bundle):
    manifest = json.loads((tiny_bundle / "manifest.json").read_text())
    assert manifest["schema_version"] == 2 and manifest["precision"] == "fp32"
    assert set(manifest["graphs"]) == {"driving", "resampler", "decoder"}
    driving = manifest["graphs"]["driving"]
    assert [t["name"] for t in driving["inputs"]] == ["image", "speed", "target_points"]
    speed = driving["inputs"][1]
    assert speed["unit"] == "m/s" and speed["shape"] == ["batch", 1]
    path = driving["outputs"][0]
    assert path["name"] == "path" and path["shape"] == ["batch", 20, 2] and path["unit"] == "m"
    assert "x forward, y right" in path["frame"]
    for name in GRAPHS + ("parity.json", "tokenizer.json"):
        assert manifest["files"][name] == sha256_file(tiny_bundle / name)
    assert manifest["parity"]["passed"] is True
    assert set(manifest["versions"]) >= {"torch", "onnx", "onnxruntime", "rtvla_edge"}
    assert manifest["language"]["stop_ids"] == [151645, 151643]
    steps = [s["op"] for s in manifest["preprocess"]["steps"]]
    assert steps == ["crop", "resize", "convert_color", "batch"]


def test_decoder_io_follows_the_optimum_convention(tiny_bundle):
    model = onnx.load(str(tiny_bundle / "decoder.onnx"))
    inputs = [i.name for i in model.graph.input]
    outputs = [o.name for o in model.graph.output]
    assert inputs[:4] == ["input_ids", "inputs_embeds", "attention_mask", "position_ids"]
    assert inputs[4:8] == ["past_key_values.0.key", "past_key_values.0.value", "past_key_values.1.key", "past_key_values.1.value"]
    assert outputs == ["logits", "present.0.key", "present.0.value", "present.1.key", "present.1.value"]
    logits = model.graph.output[0].type.tensor_type.shape.dim
    assert [d.dim_param or d.dim_value for d in logits] == ["batch", 1, 151655]


def test_decoder_weights_are_stored_once(tiny_bundle):
    model = onnx.load(str(tiny_bundle / "decoder.onnx"))
    big = [(i.name, tuple(i.dims)) for i in model.graph.initializer if np.prod(i.dims) >= 151655]
    assert len(big) == 1, big  # the tied embedding serves the lookup and the LM head


def test_metadata_props_carry_the_key_facts(tiny_bundle):
    for name in GRAPHS:
        props = {p.key: p.value for p in onnx.load(str(tiny_bundle / name), load_external_data=False).metadata_props}
        assert props["rtvla_edge.profile"] == "rtvla-tiny"
        assert props["rtvla_edge.precision"] == "fp32"
        assert props["rtvla_edge.graph"] == name.removesuffix(".onnx")


@pytest.mark.parametrize("name", GRAPHS)
def test_graphs_pass_the_full_onnx_checker(tiny_bundle, name):
    onnx.checker.check_model(str(tiny_bundle / name), full_check=True)


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("past", [0, 1, 17])
def test_decoder_runs_at_any_batch_and_past_length(tiny_bundle, batch, past):
    runner = LanguageRunner(open_bundle(tiny_bundle))
    new_ids, prefix = (15, 8) if past == 0 else (1, 0)  # prefill, or one decode step
    outputs = runner.decoder.run(None, decoder_feed(runner, batch, new_ids, prefix, past))
    assert outputs[0].shape == (batch, 1, 151655)
    assert outputs[1].shape == (batch, runner.kv_heads, past + prefix + new_ids, runner.head_dim)
    assert np.isfinite(outputs[0]).all()


def test_decode_step_logits_equal_full_recomputation(tiny_bundle, tiny_student):
    """ORT step t (KV cache) == ORT fresh prefill of the same sequence == torch, at every t."""
    import torch

    runner = LanguageRunner(open_bundle(tiny_bundle))
    visual = np.random.default_rng(3).normal(size=(2, 32, 64)).astype(np.float32)
    commentary = runner.generate(visual, 12, stop_ids=(), return_logits=True)
    latents = runner.latents(visual)
    for t in range(commentary.tokens.shape[1]):
        recomputed = runner.logits_without_cache(latents, commentary.tokens[:, :t])
        np.testing.assert_allclose(commentary.step_logits[:, t], recomputed, atol=1e-4, rtol=1e-3)
    prompt = torch.tensor(tiny_student.cfg.language.prompt_ids).expand(2, -1)
    ids = torch.cat([prompt, torch.from_numpy(commentary.tokens[:, :-1])], dim=1)
    with torch.no_grad():
        reference, _ = tiny_student.decoder(ids, torch.from_numpy(latents), last_only=False)
    prompt_len = prompt.shape[1] + latents.shape[1]
    torch_steps = reference[:, prompt_len - 1:].numpy()  # logits that chose each generated token
    np.testing.assert_allclose(commentary.step_logits, torch_steps, atol=1e-4, rtol=1e-3)


def _perturb_weight(bundle_dir, graph: str = "driving.onnx"):
    """Change one weight of a graph and re-hash the manifest, as a bad export would look."""
    path = bundle_dir / graph
    model = onnx.load(str(path))
    target = max(model.graph.initializer, key=lambda t: np.prod(t.dims) if t.name.endswith("weight") else 0)
    values = onnx.numpy_helper.to_array(target).copy()
    values.flat[0] += 5.0
    target.CopyFrom(onnx.numpy_helper.from_array(values, target.name))
    onnx.save(model, str(path))
    manifest_path = bundle_dir / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["files"][graph] = sha256_file(path)
    manifest_path.write_text(json.dumps(manifest))


def test_validate_passes_on_a_read_only_bundle_and_reports_where_asked(bundle_copy, tiny_ckpt, tmp_path):
    """A deployed bundle is read-only: validate must not write into it (it used to add reports/)."""
    before = sorted((p.relative_to(bundle_copy), p.stat().st_mtime_ns) for p in bundle_copy.rglob("*"))
    for path in [bundle_copy, *bundle_copy.iterdir()]:
        path.chmod(path.stat().st_mode & ~0o222)
    try:
        result = CliRunner().invoke(main, ["validate", str(bundle_copy), "--ckpt", str(tiny_ckpt), "--samples", "2",
                                           "--json", "--report", str(tmp_path / "parity-report.json")])
    finally:
        for path in [bundle_copy, *bundle_copy.iterdir()]:
            path.chmod(path.stat().st_mode | 0o200)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["passed"] and report["checkpoint_matches_export"]
    assert report["report_file"] == str(tmp_path / "parity-report.json")
    assert json.loads((tmp_path / "parity-report.json").read_text())["passed"] is True
    assert sorted((p.relative_to(bundle_copy), p.stat().st_mtime_ns) for p in bundle_copy.rglob("*")) == before


def test_perturbed_graph_fails_validate_with_the_parity_code_and_names_the_output(bundle_copy, tiny_ckpt):
    _perturb_weight(bundle_copy)
    result = CliRunner().invoke(main, ["validate", str(bundle_copy), "--ckpt", str(tiny_ckpt), "--samples", "2"])
    assert result.exit_code == EXIT_PARITY, result.output
    assert "FAIL" in result.stdout
    assert "visual_tokens: max abs" in result.stderr


def test_tampered_bundle_is_refused_and_the_file_named(bundle_copy, tiny_ckpt):
    with open(bundle_copy / "resampler.onnx", "r+b") as f:
        f.seek(-4, 2)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(BundleIntegrityError, match=r"resampler\.onnx was modified after export"):
        open_bundle(bundle_copy)
    result = CliRunner().invoke(main, ["validate", str(bundle_copy), "--ckpt", str(tiny_ckpt)])
    assert result.exit_code == EXIT_ERROR
    assert "resampler.onnx was modified after export" in result.stderr


def test_export_refuses_a_non_empty_output_dir_unless_forced(tmp_path, tiny_ckpt):
    out = tmp_path / "bundle"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    with pytest.raises(OutputDirError, match=r"exists and is not empty \(pass --force to replace a bundle\)"):
        export_bundle(tiny_ckpt, out)
    assert (out / "keep.txt").read_text() == "user data"


def test_export_to_an_unwritable_place_is_a_typed_error(tmp_path, tiny_ckpt):
    with pytest.raises(OutputDirError, match=r"cannot write in /proc"):
        export_bundle(tiny_ckpt, "/proc/rtvla-bundle")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputDirError, match="parent directory .* does not exist|expected a directory path"):
        export_bundle(tiny_ckpt, blocker / "bundle")


def test_bad_checkpoint_leaves_no_bundle(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"")
    out = tmp_path / "bundle"
    result = CliRunner().invoke(main, ["export", str(bad), "-o", str(out)])
    assert result.exit_code == EXIT_ERROR
    assert "bad.pt" in result.stderr
    assert not out.exists() and not list(tmp_path.glob(".bundle.partial-*"))
    with pytest.raises(CheckpointTruncatedError):
        export_bundle(bad, out)


def test_images_folder_without_images_is_refused_before_export(tmp_path, tiny_ckpt):
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "notes.txt").write_text("no images here")
    (folder / "broken.png").write_bytes(b"not a png")
    with pytest.raises(ImageFolderError, match=r"expected readable images .* found 1 unreadable \(broken\.png\)"):
        export_bundle(tiny_ckpt, tmp_path / "bundle", images=folder)
    assert not (tmp_path / "bundle").exists()


def test_parity_failure_during_export_leaves_no_bundle(tmp_path, tiny_ckpt, monkeypatch):
    from rtvla_edge.exporters import student

    real_export = student.export_graph

    def export_then_corrupt(module, args, names, spec, directory, opset, props, passes=()):
        path = real_export(module, args, names, spec, directory, opset, props, passes=passes)
        if spec.name == "driving":
            model = onnx.load(str(path))
            weight = max(model.graph.initializer, key=lambda t: np.prod(t.dims))
            values = onnx.numpy_helper.to_array(weight).copy() * 1.5
            weight.CopyFrom(onnx.numpy_helper.from_array(values, weight.name))
            onnx.save(model, str(path))
        return path

    monkeypatch.setattr(student, "export_graph", export_then_corrupt)
    out = tmp_path / "bundle"
    with pytest.raises(ParityError, match="parity failed, no bundle written") as info:
        export_bundle(tiny_ckpt, out, samples=1)
    assert not info.value.report.passed
    assert not out.exists() and not list(tmp_path.glob(".bundle.partial-*"))


def test_force_replaces_an_existing_bundle(tmp_path, tiny_bundle, tiny_ckpt):
    out = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, out)
    (out / "stale.txt").write_text("old")
    result = export_bundle(tiny_ckpt, out, force=True, samples=1)
    assert result.report.passed
    assert not (out / "stale.txt").exists()
    open_bundle(out)


def test_export_cli_json_reports_sizes_and_parity(tmp_path, tiny_ckpt):
    out = tmp_path / "bundle"
    result = CliRunner().invoke(main, ["export", str(tiny_ckpt), "-o", str(out), "--samples", "1", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["parity"]["passed"] and data["bytes"]["decoder.onnx"] > 19e6
    assert "export decoder.onnx" in result.stderr  # progress goes to stderr


def test_runtime_session_reports_cpu(tiny_bundle):
    _, status = open_session(tiny_bundle / "driving.onnx", SessionConfig())
    assert status.in_use[0] == "CPUExecutionProvider" and not status.downgraded


def test_lm_head_reads_the_embedding_table_in_place(tiny_bundle):
    """Gemm(transB=1) on the stored (V, D) table, not MatMul(Transpose(table)): onnxruntime folds the
    latter into a second, transposed copy of the table when it loads the graph."""
    model = onnx.load(str(tiny_bundle / "decoder.onnx"))
    table = next(i.name for i in model.graph.initializer if tuple(i.dims) == (151655, 32))
    consumers = [n for n in model.graph.node if table in n.input]
    assert sorted(n.op_type for n in consumers) == ["Gather", "Gemm"]
    gemm = next(n for n in consumers if n.op_type == "Gemm")
    assert {a.name: a.i for a in gemm.attribute}.get("transB") == 1


def test_fused_rope_export_passes_parity_and_is_recorded(tmp_path, tiny_ckpt):
    result = export_bundle(tiny_ckpt, tmp_path / "bundle", samples=1, fuse_rope=True)
    assert result.report.passed
    passes = result.manifest["graphs"]["driving"]["graph_passes"]
    # q and k of 2 blocks; per-token position ids, which OpenVINO reads as onnxruntime does
    assert passes == [{"pass": "fuse_patch_rope", "rewrites": 4, "rotary_position_ids": "per token"}]
    ops = {(n.domain, n.op_type) for n in onnx.load(str(result.bundle / "driving.onnx")).graph.node}
    assert ("com.microsoft", "RotaryEmbedding") in ops
    assert "graph_passes" not in result.manifest["graphs"]["decoder"]
