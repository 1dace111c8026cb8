"""Reduced-precision bundles end to end on the tiny student: derive, manifest, metadata, validate,
profile side by side, and every bad input as a typed error with nothing left behind.

The tiny student's decoder is random: its language figures are reported and cannot be judged
(passed null); the trained-decoder judge is switched off here (--no-trained-judge) and run by
tests/quantize/test_trained_judge.py.
"""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, EXIT_PARITY, EXIT_USAGE, main
from tests.conftest import SHARED_TOKENIZER

CALIBRATION = ("--calibration-samples", "4")


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def int4_bundle(tiny_ckpt, tmp_path_factory):
    """`export --precision int4` straight from the checkpoint (the fp32 bundle is made and proven on the way)."""
    parent = tmp_path_factory.mktemp("int4")
    out = parent / "tiny-int4"
    tokenizer = ("--tokenizer", SHARED_TOKENIZER) if SHARED_TOKENIZER.is_file() else ()  # encodes the held-out text
    result = run("export", tiny_ckpt, "-o", out, "--precision", "int4", "--samples", 2, "--no-trained-judge",
                 *CALIBRATION, *tokenizer, "--json")
    assert result.exit_code == EXIT_OK, result.output
    assert [p.name for p in parent.iterdir()] == ["tiny-int4"]  # the fp32 staging bundle is gone
    return out, json.loads(result.stdout)


def test_int4_bundle_manifest_records_precision_recipe_calibration_and_gates(int4_bundle, tiny_bundle):
    out, data = int4_bundle
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["precision"] == "int4" and data["precision"] == "int4"
    assert manifest["graph_precisions"] == {"driving": "int8", "resampler": "int8", "decoder": "int4"}
    graphs = manifest["graphs"]
    decoder = graphs["decoder"]["recipe"]
    assert (decoder["op"], decoder["bits"], decoder["block_size"], decoder["accuracy_level"]) == ("MatMulNBits", 4, 32, 4)
    assert decoder["lm_head"] == "MatMulNBits" and decoder["embedding"].startswith("GatherBlockQuantized")
    assert graphs["resampler"]["recipe"]["bits"] == 8
    assert graphs["driving"]["recipe"]["format"].startswith("QDQ")
    calibration = graphs["driving"]["calibration"]
    assert calibration["kind"] == "synthetic" and calibration["samples"] == 4 and len(calibration["sha256"]) == 64
    for name in ("driving", "resampler", "decoder"):
        gate = manifest["parity"]["gates"][name]
        assert gate["passed"] is (None if name == "decoder" else True) and gate["checks"]
        props = {p.key: p.value for p in onnx.load(str(out / graphs[name]["file"])).metadata_props}
        assert props["rtvla_edge.precision"] == graphs[name]["precision"]
    assert manifest["parity"]["passed"] is None  # nothing failed, and the untrained decoder was not judged
    entries = manifest["parity"]["checks"]
    assert entries == json.loads((out / "gates.json").read_text())["checks"]  # the same entries, both places
    assert {tuple(sorted(e)) for e in entries} == {("graph", "judged_on", "limit", "margin", "metric", "passed", "side",
                                                    "value")}
    assert {e["passed"] for e in entries if e["graph"] == "decoder"} == {None}
    assert manifest["parity"]["text"]["source"] == "the shipped default (texts/held-out.txt)"
    assert manifest["derived_from"]["precision"] == "fp32"
    assert (out / "gates.json").is_file() and "gates.json" in manifest["files"]
    # graph I/O is the fp32 bundle's: the same runners drive it; an fp32 bundle records fp32 per graph.
    # The one difference: the fused decoder (GroupQueryAttention) says its attention_mask is narrower.
    assert decoder["layout"] == "fused: GroupQueryAttention, SkipSimplifiedLayerNormalization"
    assert graphs["decoder"]["attention"] == "GroupQueryAttention"
    fp32 = json.loads((tiny_bundle / "manifest.json").read_text())
    assert fp32["precision"] == "fp32" and "derived_from" not in fp32 and "attention" not in fp32["graphs"]["decoder"]
    for name in graphs:
        assert fp32["graphs"][name]["precision"] == "fp32"
        inputs = [t for t in graphs[name]["inputs"] if t["name"] != "attention_mask"]
        assert inputs == [t for t in fp32["graphs"][name]["inputs"] if t["name"] != "attention_mask"]
        assert graphs[name]["outputs"] == fp32["graphs"][name]["outputs"]
    mask = next(t for t in graphs["decoder"]["inputs"] if t["name"] == "attention_mask")
    assert mask["description"].startswith("1 for every past and new position to attend to: ones, then zeros on the right")
    names = {node.op_type for node in onnx.load(str(out / "decoder.onnx")).graph.node}
    assert {"GroupQueryAttention", "SkipSimplifiedLayerNormalization", "MatMulNBits"} <= names
    assert (out / "decoder.onnx").stat().st_size < (tiny_bundle / "decoder.onnx").stat().st_size / 4


def test_int4_bundle_runs_in_the_embedded_runtime(int4_bundle):
    from rtvla_edge.runtime.language import LanguageRunner
    from rtvla_edge.runtime.manifest import open_bundle

    bundle = open_bundle(int4_bundle[0])  # hashes verified
    runner = LanguageRunner(bundle)
    visual = np.random.default_rng(0).standard_normal((1, *runner.visual_shape)).astype(np.float32)
    commentary = runner.generate(visual, 5, stop_ids=())
    assert commentary.tokens.shape == (1, 5)


def test_validate_applies_the_bundles_own_gates(int4_bundle, tiny_ckpt):
    result = run("validate", int4_bundle[0], "--ckpt", tiny_ckpt, "--samples", 2, "--no-trained-judge", "--json")
    assert result.exit_code == EXIT_OK, result.output
    data = json.loads(result.stdout)
    assert data["passed"] is None and data["precision"] == "int4+int8"  # an untrained decoder: not judged
    assert {c["metric"] for c in data["checks"]} >= {"path_max_m", "path_max_rel", "visual_cosine_min", "kl_mean",
                                                     "same_top1", "ppl_ratio"}
    decoder = [c for c in data["checks"] if c["graph"] == "decoder"]
    assert decoder and all(c["passed"] is None for c in decoder)
    if SHARED_TOKENIZER.is_file():  # the bundle can encode the held-out text: its figures are measured
        assert all(c["value"] is not None for c in decoder)
    assert all(c["passed"] is True for c in data["checks"] if c["graph"] != "decoder")
    assert any("untrained weights: the language gate cannot judge this model" in n for n in data["notes"])
    text = run("validate", int4_bundle[0], "--ckpt", tiny_ckpt, "--samples", 2, "--no-trained-judge")
    assert text.exit_code == EXIT_OK and "n/j  decoder: kl_mean" in text.stdout
    assert text.stdout.rstrip().endswith("NOT JUDGED (nothing failed; see n/j above)")


def test_a_failed_gate_exits_3_names_graph_metric_margin_and_leaves_no_bundle(tiny_bundle, tiny_ckpt, tmp_path):
    import tomllib
    from importlib import resources

    text = (resources.files("rtvla_edge") / "profiles" / "rtvla-tiny.toml").read_text()
    strict = tmp_path / "strict.toml"
    strict.write_text(text + "\n[gates.int8]\npath_max_m = 1e-9\n")  # over the student gates, metric by metric
    assert tomllib.loads(strict.read_text())["gates"]["int8"]["path_max_m"] == 1e-9
    out = tmp_path / "int8"
    result = run("quantize", tiny_bundle, "-o", out, "--precision", "int8", "--ckpt", tiny_ckpt, "--profile", strict,
                 "--samples", 2, "--no-trained-judge", *CALIBRATION)
    assert result.exit_code == EXIT_PARITY, result.output
    assert "gate failed, no bundle written: driving: path_max_m = " in result.stderr
    assert "needs <= 1e-09 (fails by " in result.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == [strict]  # no staging left either


def test_profile_rows_time_several_bundles_side_by_side(int4_bundle, tiny_bundle):
    from rtvla_edge.profiling.report import sections
    from rtvla_edge.profiling.students import student_rows
    from rtvla_edge.runtime.targets import load_target

    rows = student_rows([tiny_bundle, int4_bundle[0]], load_target("cpu"), 1, warmup=1, iters=2, tokens=3,
                        teacher_timings={})
    assert [r["precision"] for r in rows] == ["fp32", "int4"]
    assert rows[1]["graph_precisions"] == {"driving": "int8", "resampler": "int8", "decoder": "int4"}
    assert rows[0]["vision_speedup_vs_first"] == 1.0 and rows[1]["token_ms"] > 0 and rows[1]["prefill_ms"] > 0
    report = {"settings": {"provider": "cpu", "threads": 1, "tokens": 3}, "table": [], "students": rows,
              "modes": {}, "eager": {}, "efficiency": {}}
    titles = [title for title, *_ in sections(report)]
    assert any(t.startswith("student bundles side by side") for t in titles)


# --- bad input ------------------------------------------------------------------------------------
def test_unknown_precision_is_a_usage_error(tiny_bundle, tiny_ckpt, tmp_path):
    for args in (("export", tiny_ckpt), ("quantize", tiny_bundle, "--ckpt", tiny_ckpt)):
        result = run(*args, "-o", tmp_path / "x", "--precision", "int3")
        assert result.exit_code == EXIT_USAGE
        assert "unknown precision 'int3': expected one of fp32, fp16, int8, int4, auto" in result.stderr


def test_fp16_on_a_cpu_target_is_an_error_naming_the_target(tiny_bundle, tiny_ckpt, tmp_path):
    result = run("quantize", tiny_bundle, "-o", tmp_path / "x", "--precision", "fp16", "--ckpt", tiny_ckpt)
    assert result.exit_code == EXIT_ERROR
    assert result.stderr.startswith("error: precision fp16 targets a GPU (cuda, tensorrt); target 'cpu' runs on ['cpu']")
    assert not (tmp_path / "x").exists()


def test_calibration_folder_without_images_is_a_typed_error_before_any_work(tiny_bundle, tiny_ckpt, tmp_path):
    empty = tmp_path / "frames"
    empty.mkdir()
    (empty / "notes.txt").write_text("no image here")
    result = run("quantize", tiny_bundle, "-o", tmp_path / "x", "--precision", "int8", "--ckpt", tiny_ckpt,
                 "--calibrate-images", empty, "--no-trained-judge")
    assert result.exit_code == EXIT_ERROR
    assert result.stderr == (f"error: --calibrate-images {empty}: expected readable images "
                             f"(.png, .jpg, .jpeg, .bmp, .webp), found none\n")  # before the checkpoint loads
    assert not (tmp_path / "x").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]


def test_quantize_refuses_a_reduced_bundle_and_a_foreign_checkpoint(int4_bundle, tiny_bundle, tmp_path):
    result = run("quantize", int4_bundle[0], "-o", tmp_path / "x", "--precision", "int8", "--ckpt", tmp_path / "c.pt")
    assert result.exit_code == EXIT_ERROR and "expected an fp32 bundle to derive from, found precision 'int4'" in result.stderr
    other = tmp_path / "other.pt"
    assert run("init", "--profile", "rtvla-tiny", "-o", other, "--seed", 9).exit_code == EXIT_OK
    result = run("quantize", tiny_bundle, "-o", tmp_path / "y", "--precision", "int8", "--ckpt", other)
    assert result.exit_code == EXIT_ERROR and "is not the one bundle" in result.stderr
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_auto_bounds_belong_to_auto(tiny_bundle, tiny_ckpt, tmp_path):
    result = run("quantize", tiny_bundle, "-o", tmp_path / "x", "--precision", "int8", "--ckpt", tiny_ckpt,
                 "--max-path-error", 0.1)
    assert result.exit_code == EXIT_USAGE and "apply to --precision auto" in result.stderr
    result = run("quantize", tiny_bundle, "-o", tmp_path / "x", "--precision", "auto", "--ckpt", tiny_ckpt)
    assert result.exit_code == EXIT_USAGE and "--precision auto needs --max-path-error METRES" in result.stderr
    result = run("export", tiny_ckpt, "-o", tmp_path / "x", "--calibrate-images", tmp_path)
    assert result.exit_code == EXIT_USAGE and "--calibrate-images apply to a reduced precision" in result.stderr
    result = run("quantize", tiny_bundle, "-o", tmp_path / "x", "--precision", "auto", "--max-path-error", 0.1,
                 "--ckpt", tiny_ckpt, "--reuse-graphs", tiny_bundle)
    assert result.exit_code == EXIT_USAGE and ("--reuse-graphs applies to a fixed precision; --precision auto "
                                               "builds its bundle from the graphs it measured") in result.stderr
    assert not (tmp_path / "x").exists()


def test_auto_keeps_per_graph_the_fastest_precision_that_passes_and_prints_its_table(tiny_bundle, tiny_ckpt, tmp_path):
    out = tmp_path / "auto"
    result = run("quantize", tiny_bundle, "-o", out, "--precision", "auto", "--max-path-error", 0.05, "--ckpt", tiny_ckpt,
                 "--samples", 2, "--no-trained-judge", *CALIBRATION, "--json")
    assert result.exit_code == EXIT_OK, result.output
    data = json.loads(result.stdout)
    table = data["auto"]
    assert "precision auto: per graph, the fastest that passes its gates (driving: path_max_m 0.05)" in result.stderr
    for graph, chosen in table["choice"].items():
        rows = [r for r in table["rows"] if r["graph"] == graph]
        assert {r["precision"] for r in rows} >= {"fp32", "int8"}
        passing = [r for r in rows if r["verdict"] is True]
        assert chosen == (min(passing, key=lambda r: r["ms"])["precision"] if passing else "fp32")
        assert [r["precision"] for r in rows if r["chosen"]] == [chosen]
        if chosen != "fp32":  # the measured candidate's graph is built into the bundle, not converted again
            assert f"{graph}: reused from " in result.stderr, result.stderr
    assert "not reused" not in result.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["precision"] == "auto" and manifest["graph_precisions"] == table["choice"]
    driving = manifest["parity"]["gates"]["driving"]
    if table["choice"]["driving"] == "fp32":  # the tiny graph may run faster unquantized: proven at export
        assert driving["passed"] is True and driving["checks"] == [] and driving["proven"].startswith("fp32")
    else:
        assert next(c for c in driving["checks"] if c["metric"] == "path_max_m")["limit"] <= 0.05  # the user's bound
    # An untrained decoder cannot be judged, and with the trained judge off nothing judged its recipe:
    # auto keeps it fp32 and says why.
    assert table["choice"]["decoder"] == "fp32"
    assert "not chosen: cannot judge (decoder: ppl_ratio = " in result.stderr


def test_int4_reuses_an_int8_derivations_driving_graph_and_resampler(tiny_bundle, tiny_ckpt, tmp_path):
    """--reuse-graphs copies the graphs whose precision, calibration and weight range match: the
    int4 bundle's int8 driving graph and resampler are the int8 bundle's bytes, its decoder its own,
    and its gates are still run on it."""
    int8, int4 = tmp_path / "int8", tmp_path / "int4"
    common = ("--ckpt", tiny_ckpt, "--samples", 2, "--no-trained-judge", *CALIBRATION)
    assert run("quantize", tiny_bundle, "-o", int8, "--precision", "int8", *common).exit_code == EXIT_OK
    result = run("quantize", tiny_bundle, "-o", int4, "--precision", "int4", *common, "--reuse-graphs", int8)
    assert result.exit_code == EXIT_OK, result.output
    assert f"driving: reused from {int8}" in result.stderr and f"resampler: reused from {int8}" in result.stderr
    assert "decoder: int4" in result.stderr
    manifest = json.loads((int4 / "manifest.json").read_text())
    source = json.loads((int8 / "manifest.json").read_text())
    for graph in ("driving", "resampler"):
        ours, theirs = onnx.load(int4 / f"{graph}.onnx"), onnx.load(int8 / f"{graph}.onnx")
        assert [t.raw_data for t in ours.graph.initializer] == [t.raw_data for t in theirs.graph.initializer]
        assert manifest["graphs"][graph]["recipe"] == source["graphs"][graph]["recipe"]
    assert manifest["parity"]["passed"] is not False and manifest["graphs"]["decoder"]["precision"] == "int4"
    other = run("quantize", tiny_bundle, "-o", tmp_path / "int4b", "--precision", "int4", *common[:-2],
                "--calibration-samples", 3, "--reuse-graphs", int8)
    assert other.exit_code == EXIT_OK
    assert f"driving: not reused from {int8}: it was calibrated on other frames" in other.stderr


def test_reuse_refuses_graphs_derived_from_another_fp32_bundle(int4_bundle, tiny_bundle, tiny_ckpt, tmp_path):
    result = run("quantize", tiny_bundle, "-o", tmp_path / "x", "--precision", "int8", "--ckpt", tiny_ckpt,
                 "--reuse-graphs", int4_bundle[0])
    assert result.exit_code == EXIT_ERROR
    assert result.stderr == (f"error: --reuse-graphs {int4_bundle[0]}: expected a bundle derived from {tiny_bundle} "
                             f"as it is now, found one derived from another fp32 bundle\n")
    assert not (tmp_path / "x").exists()
