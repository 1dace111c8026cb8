"""`rtvla-edge profile` on the tiny bundles: the report's fields and their consistency, the extras
(Markdown, PNG, trace), provider errors, target profiles, and the harness's budget and trace logic.

No test asserts a wall-clock bound: the numbers are checked for sanity and for consistency with each
other, never against a speed this machine might not have.
"""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import onnxruntime as ort
import pytest
from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_USAGE, main
from rtvla_edge.core.errors import UnknownProfileError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.exporters.cache import cached_artefacts
from rtvla_edge.profiling import timing as timing_module
from rtvla_edge.profiling.timing import measure
from rtvla_edge.profiling.trace import summarize_trace
from rtvla_edge.runtime.targets import load_target

MODES = ("student_vision", "student_vision_language", "student_eager", "teacher_vision", "teacher_kv", "teacher_shipped")
ITERS, WARMUP, TOKENS = 3, 1, 4


@pytest.fixture(scope="module")
def tiny_teacher(tmp_path_factory):
    """A simlingo-tiny checkpoint and bundle, made through the artefact cache the demo uses."""
    return cached_artefacts("simlingo-tiny", 0, root=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def profiled(tmp_path_factory, tiny_bundle, tiny_ckpt, tiny_teacher):
    """One profile run with every extra on; (report, output directory)."""
    out = tmp_path_factory.mktemp("profile")
    result = CliRunner().invoke(main, [
        "profile", str(tiny_bundle), "--teacher", str(tiny_teacher.bundle), "--ckpt", str(tiny_ckpt),
        "--iters", str(ITERS), "--warmup", str(WARMUP), "--tokens", str(TOKENS), "--json",
        "--markdown", str(out / "profile.md"), "--plot", str(out / "latency.png"), "--trace", str(out / "trace"),
    ])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout), out


def check_stats(stats: dict, count: int) -> None:
    assert stats["count"] == count == len(stats["samples_ms"])
    assert all(v > 0 for v in stats["samples_ms"])
    assert 0 < stats["p50_ms"] <= stats["p90_ms"] <= stats["p99_ms"] <= stats["max_ms"]
    assert stats["std_ms"] >= 0 and stats["mean_ms"] > 0
    assert stats["p50_ms"] == pytest.approx(float(np.percentile(stats["samples_ms"], 50)))


def test_every_mode_is_measured_with_sane_statistics(profiled):
    report, _ = profiled
    assert report["format"] == "rtvla-edge/profile"
    assert set(report["modes"]) == set(MODES)
    for name, mode in report["modes"].items():
        check_stats(mode, ITERS)
        assert mode["iterations_requested"] == ITERS and not mode["truncated"], name
    language = report["modes"]["student_vision_language"]["parts"]
    check_stats(language["prefill_ms"], ITERS)
    check_stats(language["token_ms"], ITERS * (TOKENS - 1))  # every run decodes exactly TOKENS tokens
    for mode in ("teacher_kv", "teacher_shipped"):
        check_stats(report["modes"][mode]["parts"]["token_ms"], ITERS * (TOKENS - 1))
    assert report["settings"] == {**report["settings"], "iters": ITERS, "warmup": WARMUP, "tokens": TOKENS}


def test_speedups_are_teacher_over_student_from_the_same_report(profiled):
    report, _ = profiled
    p50 = {name: mode["p50_ms"] for name, mode in report["modes"].items()}
    speedups = report["speedups"]
    assert speedups["vision_language_vs_shipped"] == pytest.approx(p50["teacher_shipped"] / p50["student_vision_language"])
    assert speedups["vision_language_vs_kv"] == pytest.approx(p50["teacher_kv"] / p50["student_vision_language"])
    assert speedups["vision_vs_teacher_vision"] == pytest.approx(p50["teacher_vision"] / p50["student_vision"])
    assert speedups["vision_vs_shipped"] == pytest.approx(p50["teacher_shipped"] / p50["student_vision"])
    rows = {row["mode"]: row for row in report["table"]}
    assert list(rows) == ["teacher_shipped", "teacher_kv", "teacher_vision", "student_vision_language", "student_vision"]
    for mode, row in rows.items():
        assert row["ms_per_frame"] == p50[mode]
        assert row["speedup_vs_shipped"] == pytest.approx(p50["teacher_shipped"] / p50[mode])
    eager = report["eager"]
    assert eager["available"] and eager["checkpoint_matches_bundle"]
    assert eager["speedup_onnxruntime_over_eager"] == pytest.approx(
        p50["student_eager"] / report["modes"]["student_vision"]["parts"]["inference_ms"]["p50_ms"])


def test_a_tiny_teacher_is_never_called_simlingo(profiled):
    report, _ = profiled
    teacher_rows = [row for row in report["table"] if row["mode"].startswith("teacher")]
    assert all(row["model"] != "SimLingo" and "not its size" in row["model"] for row in teacher_rows)
    assert any("simlingo-tiny is a SimLingo-shaped model" in note for note in report["notes"])


def test_limits_efficiency_and_stamp(profiled, tiny_bundle, tiny_teacher):
    report, _ = profiled
    for when in ("before", "after"):
        limits = report["limits"][when]
        assert limits["gemm_gflops_numpy"] > 0 and limits["gemm_gflops_ort"] > 0 and limits["bandwidth_gbs"] > 0
        assert limits["threads"] == report["settings"]["threads"]
    efficiency = report["efficiency"]
    for name in ("student_driving_graph", "student_driving_eager", "teacher_vision_frame"):
        assert efficiency[name]["gflops_per_frame"] > 0 and efficiency[name]["fraction_of_gemm_peak"] > 0
    for name in ("student_decode_step", "teacher_decode_step"):
        assert efficiency[name]["weight_bytes_per_step"] > 0 and efficiency[name]["fraction_of_bandwidth"] > 0
    stamp = report["stamp"]
    assert stamp["cpu"] and stamp["threads"] == report["settings"]["threads"]
    assert stamp["versions"]["onnxruntime"] == ort.__version__ and stamp["versions"]["rtvla-edge"]
    assert stamp["providers_in_use"] == ["CPUExecutionProvider"] and stamp["downgrades"] == []
    assert stamp["precision"] == {"bundle": "fp32", "execution": "fp32"}
    assert stamp["student_bundle"]["manifest_sha256"] == sha256_file(tiny_bundle / "manifest.json")
    assert stamp["teacher_bundle"]["manifest_sha256"] == sha256_file(tiny_teacher.bundle / "manifest.json")
    assert stamp["machine_load"]["seconds"] > 0


def test_markdown_plot_and_trace(profiled):
    report, out = profiled
    markdown = (out / "profile.md").read_text()
    assert "| model | modality | decoding | ms/frame |" in markdown and "| ---: |" in markdown
    image = cv2.imread(str(out / "latency.png"))
    assert image is not None and image.shape[0] > 100 and image.shape[1] > 100
    graphs = report["trace"]["graphs"]
    assert set(graphs) == {"student_driving", "student_resampler", "student_decoder",
                           "teacher_prefix", "teacher_decoder", "teacher_waypoint_heads"}
    for name, summary in graphs.items():
        json.loads((out / "trace" / f"{name}.json").read_text())
        assert summary["runs"] >= 1
        assert sum(op["share"] for op in summary["top_ops"]) == pytest.approx(1.0, abs=1e-6), name
        assert 0 < summary["kernel_share"] <= 1.0 + 1e-6
    assert graphs["student_decoder"]["runs"] == TOKENS  # the warm-up commentary's steps were skipped


def test_text_report_has_the_table_one_rows(tiny_bundle):
    result = CliRunner().invoke(main, ["profile", str(tiny_bundle), "--iters", "2", "--warmup", "0", "--tokens", "2"])
    assert result.exit_code == 0, result.output
    assert "RT-VLA (rtvla-tiny)" in result.stdout and "Vision+Language" in result.stdout
    assert "no --ckpt given" in result.stdout  # the missing eager baseline is said, not hidden


def test_unavailable_provider_lists_the_available_ones(tiny_bundle):
    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA: nothing to refuse")
    result = CliRunner().invoke(main, ["profile", str(tiny_bundle), "--provider", "cuda"])
    assert result.exit_code == EXIT_ERROR
    assert "CUDAExecutionProvider" in result.stderr
    assert all(name in result.stderr for name in ort.get_available_providers())


def test_teacher_and_teacher_profile_are_exclusive(tiny_bundle):
    result = CliRunner().invoke(main, ["profile", str(tiny_bundle), "--teacher", "a", "--teacher-profile", "simlingo"])
    assert result.exit_code == EXIT_USAGE


def test_cached_artefacts_are_reused(tiny_teacher):
    again = cached_artefacts("simlingo-tiny", 0, root=tiny_teacher.checkpoint.parents[1])
    assert again.built == () and again.bundle == tiny_teacher.bundle


def test_budget_stops_early_and_says_so(monkeypatch):
    clock = iter(np.arange(0, 1000, 5.0))  # every perf_counter() call is 5 s later
    monkeypatch.setattr(timing_module.time, "perf_counter", lambda: float(next(clock)))
    result = measure(lambda: None, warmup=0, iters=10, budget_s=30)
    assert result.truncated and len(result.samples_ms) < 10
    assert f"measured {len(result.samples_ms)} of 10" in result.note and "nothing extrapolated" in result.note


def test_trace_skips_warm_up_runs(tmp_path):
    def run(ts, ops):
        events = [{"cat": "Session", "name": "model_run", "ts": ts, "dur": 100}]
        return events + [{"cat": "Node", "name": f"n{i}_kernel_time", "ts": ts + 10 * i, "dur": d,
                          "args": {"op_name": op}} for i, (op, d) in enumerate(ops)]
    events = run(0, [("Conv", 90)]) + run(1000, [("MatMul", 60), ("Add", 20)]) + run(2000, [("MatMul", 60), ("Add", 20)])
    path = tmp_path / "trace.json"
    path.write_text(json.dumps(events))
    summary = summarize_trace(path, skip_runs=1)
    assert summary.runs == 2 and [op.op for op in summary.ops] == ["MatMul", "Add"]
    assert summary.ops[0].share == pytest.approx(0.75) and summary.ops[0].ms_per_run == pytest.approx(0.06)
    assert summary.kernel_share == pytest.approx(0.8)


def test_target_profiles(monkeypatch, tmp_path):
    monkeypatch.setenv("RTVLA_EDGE_CACHE", str(tmp_path))
    cpu, cuda, trt = load_target("cpu"), load_target("cuda"), load_target("tensorrt")
    assert cpu.providers == ("cpu",) and cpu.precision == "fp32" and cpu.threads is None
    assert cuda.providers == ("cuda",) and cuda.provider_options["cuda"]["use_tf32"] == "1"
    assert trt.providers == ("tensorrt", "cuda") and trt.provider_options["tensorrt"]["trt_fp16_enable"] == "1"
    assert trt.provider_options["tensorrt"]["trt_engine_cache_path"] == str(tmp_path / "trt-engines")
    assert cpu.session_config(threads=3).threads == 3
    with pytest.raises(UnknownProfileError, match="'cpu', 'cpu-shared', 'cuda', 'openvino', 'openvino-bf16', 'tensorrt'"):
        load_target("tpu")
    assert load_target("cpu-shared").spin is False


@pytest.mark.gpu
@pytest.mark.parametrize("provider", ["cuda", "tensorrt"])
def test_gpu_targets(provider, tiny_bundle):
    needed = {"cuda": "CUDAExecutionProvider", "tensorrt": "TensorrtExecutionProvider"}[provider]
    if needed not in ort.get_available_providers():
        pytest.skip(f"needs onnxruntime with {needed} and a GPU (this one has {ort.get_available_providers()}); "
                    f"benchmarks/gpu_check.sh runs it on a GPU machine")
    result = CliRunner().invoke(main, ["profile", str(tiny_bundle), "--provider", provider, "--iters", "3", "--json"])
    assert result.exit_code == 0, result.output
    assert needed in json.loads(result.stdout)["stamp"]["providers_in_use"]


def test_patch_rope_pass_keeps_the_driving_graph_s_outputs(tiny_bundle, tmp_path):
    """The graph pass offered to the exporter (it shortens the driving graph by 12 nodes per q and k)."""
    import onnx

    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.exporters.passes import fuse_patch_rope

    model = onnx.load(str(tiny_bundle / "driving.onnx"))
    before = len(model.graph.node)
    rewrites = fuse_patch_rope(model)
    assert rewrites == 2 * load_profile("rtvla-tiny").config.vision.depth  # q and k of every block
    assert len(model.graph.node) < before - 10 * rewrites
    fused = tmp_path / "driving.onnx"
    onnx.save(model, str(fused))
    onnx.checker.check_model(str(fused), full_check=True)
    rng = np.random.default_rng(0)
    feed = {"image": rng.integers(0, 256, (2, 56, 112, 3), dtype=np.uint8),
            "speed": rng.uniform(0, 15, (2, 1)).astype(np.float32),
            "target_points": rng.uniform(-10, 30, (2, 2, 2)).astype(np.float32)}
    original, rewritten = (ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
                           for p in (tiny_bundle / "driving.onnx", fused))
    for expected, found in zip(original.run(None, feed), rewritten.run(None, feed)):
        np.testing.assert_allclose(found, expected, atol=1e-5, rtol=1e-4)


class FakeClock:
    """perf_counter for `measure`: time moves only when the measured call says so."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_the_median_interval_is_the_order_statistics_that_cover_95_percent():
    from math import comb

    from rtvla_edge.profiling.timing import median_interval

    assert [median_interval(list(range(n))) for n in range(1, 6)] == [None] * 5  # no pair covers 95% yet
    assert median_interval([5.0, 1.0, 4.0, 2.0, 6.0, 3.0]) == (1.0, 6.0)  # n = 6: the extremes, 96.9%
    assert median_interval(list(range(1, 21))) == (6, 15)  # n = 20: x(6) and x(15), the textbook pair
    for n in range(6, 40):
        low, _ = median_interval(list(range(1, n + 1)))  # rank j = low
        covered = 1 - 2 * sum(comb(n, k) for k in range(low)) / 2 ** n
        wider = 1 - 2 * sum(comb(n, k) for k in range(low + 1)) / 2 ** n
        assert covered >= 0.95 > wider, n  # the narrowest pair that still covers 95%


def test_a_steady_mode_stops_once_its_median_is_known(monkeypatch):
    from rtvla_edge.profiling.timing import StopRule

    clock = FakeClock()
    monkeypatch.setattr(timing_module.time, "perf_counter", clock)

    def steady():
        clock.now += 0.100 + 0.001 * (clock.now * 1000 % 3)  # 100-102 ms

    result = measure(steady, warmup=0, iters=20, stop=StopRule(0.02))
    assert len(result.samples_ms) == 6 and result.stopped_by_rule and not result.truncated
    assert result.note.startswith("stopped after 6 of at most 20 runs: the median's 95% interval [")
    assert result.to_json()["median_ci95_half_width"] <= 0.02


def test_a_noisy_mode_runs_to_its_most_calls(monkeypatch):
    from rtvla_edge.profiling.timing import StopRule

    clock = FakeClock()
    monkeypatch.setattr(timing_module.time, "perf_counter", clock)
    durations = iter([0.1, 0.2] * 20)

    def noisy():
        clock.now += next(durations)

    result = measure(noisy, warmup=0, iters=20, stop=StopRule(0.02))
    assert len(result.samples_ms) == 20 and not result.stopped_by_rule and not result.truncated
    assert result.note == "" and result.median_half_width > 0.02


def test_side_by_side_rounds_stop_only_when_every_row_is_known(monkeypatch):
    from rtvla_edge.profiling import students
    from rtvla_edge.profiling.timing import StopRule

    clock = FakeClock()
    monkeypatch.setattr(time, "perf_counter", clock)  # interleaved() reads time.perf_counter
    noisy = iter([0.1, 0.2] * 4 + [0.1] * 40)

    def steady():
        clock.now += 0.1

    def settles():
        clock.now += next(noisy)

    timings = students.interleaved([steady, settles], warmup=0, iters=20, stop=StopRule(0.02))
    counts = {len(t.samples_ms) for t in timings}
    assert len(counts) == 1 and 6 < counts.pop() < 20  # one count for both rows, past the steady one's 6
    assert all(t.stopped_by_rule for t in timings)


def test_a_teacher_frame_from_the_shared_prefix_adds_its_median():
    from rtvla_edge.profiling.harness import with_shared_prefix
    from rtvla_edge.profiling.timing import Timing

    prefix = Timing([10_000.0, 10_400.0, 10_200.0], 0, 3, cpu_ms=[20_000.0] * 3)
    own = Timing([600.0, 650.0], 0, 3, cpu_ms=[1_200.0, 1_300.0], parts={"decoder_ms": [590.0, 640.0]})
    frame = with_shared_prefix(prefix, own)
    assert frame.samples_ms == [10_800.0, 10_850.0] and frame.cpu_ms == [21_200.0, 21_300.0]
    assert frame.parts == {"prefix_ms": [10_000.0, 10_400.0, 10_200.0], "decoder_ms": [590.0, 640.0]}
    assert frame.note.startswith("frame = the shared prefix pass (p50 10,200.0 ms of 3 run(s), timed once for the "
                                 "three modes) + this mode's own passes (timed after it, 2 run(s))")


def test_teacher_frames_timed_whole_take_no_shared_prefix(tiny_bundle, tiny_teacher):
    from rtvla_edge.profiling.harness import ProfileOptions, run_profile

    report = run_profile(ProfileOptions(bundle=tiny_bundle, teacher=tiny_teacher.bundle, warmup=0, iters=2, tokens=2,
                                        teacher_frames="whole"))
    assert report["settings"]["teacher_frames"] == "whole"
    for mode in ("teacher_vision", "teacher_kv", "teacher_shipped"):
        assert "shared prefix" not in report["modes"][mode]["note"]
        assert report["modes"][mode]["parts"]["prefix_ms"]["count"] == 2  # each frame ran its own prefix
    with pytest.raises(ValueError, match="teacher_frames: expected one of"):
        run_profile(ProfileOptions(bundle=tiny_bundle, teacher=tiny_teacher.bundle, teacher_frames="halves"))
