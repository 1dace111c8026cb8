"""The OpenVINO backend (runtime/openvino_backend.py): parity with onnxruntime fp32 within each
target's [gate], the backend recorded per graph, a bundle run there only once gated there
(runtime/gated_targets.py), and typed errors where OpenVINO is absent or cannot take a graph.

The test extra installs openvino, so these run in CI; the tests that need it skip with the reason
where it is not importable, and those about its absence run everywhere (the import is simulated).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.util
import sys
import threading

import numpy as np
import pytest

from rtvla_edge.core.errors import BackendUnavailableError, BackendUnsupportedError, ProfileError, ProviderError
from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.runtime import DrivingRunner, LanguageRunner, SessionConfig, open_bundle
from rtvla_edge.runtime.session import open_session, resolve_providers
from rtvla_edge.runtime.targets import load_target, target_from_dict
from rtvla_edge.validate.gates import driving_figures, judge, token_cosine

needs_openvino = pytest.mark.skipif(importlib.util.find_spec("openvino") is None,
                                    reason="openvino is not installed (pip install 'rtvla-edge[openvino]')")
SCENES = 4


def scenes():
    out = []
    for seed in range(SCENES):
        speed, targets = ego_state(seed)
        out.append((synthetic_frame(seed, width=320, height=160), float(speed[0]), targets))
    return out


def plans_of(runner: DrivingRunner) -> dict:
    """The driving outputs of SCENES seeded frames, batched as the gates read them."""
    plans = [runner.step(*scene, keep_visual_tokens=True) for scene in scenes()]
    return {name: np.stack([getattr(p, name) for p in plans]) for name in ("path", "speed_waypoints", "visual_tokens")}


def openvino_runner(bundle, target_name: str, **kwargs) -> DrivingRunner:
    target = load_target(target_name)
    return DrivingRunner(bundle, providers=target.providers, threads=2, warmup=1,
                         session_config=SessionConfig(provider_options=target.provider_options), **kwargs)


@pytest.fixture(scope="module")
def reference(tiny_bundle) -> dict:
    return plans_of(DrivingRunner(tiny_bundle, threads=2, warmup=1))


def gated_on(tiny_bundle, tiny_ckpt, out, target: str, precision: str = "fp32"):
    """tiny_bundle at `precision`, gated on `target` (what `quantize --target` does)."""
    from rtvla_edge.quantize.bundle import quantize_bundle

    return quantize_bundle(tiny_bundle, out, precision=precision, checkpoint=tiny_ckpt, target=target, samples=2,
                           tokens=4, trained_judge=False, calibration_samples=4)


@pytest.fixture(scope="module")
def gated(tiny_bundle, tiny_ckpt, tmp_path_factory) -> dict:
    """target -> tiny_bundle (fp32) gated on it."""
    if importlib.util.find_spec("openvino") is None:
        pytest.skip("openvino is not installed (pip install 'rtvla-edge[openvino]')")
    root = tmp_path_factory.mktemp("gated")
    return {target: gated_on(tiny_bundle, tiny_ckpt, root / target, target).bundle
            for target in ("openvino", "openvino-bf16")}


@pytest.fixture
def own_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("RTVLA_EDGE_CACHE", str(tmp_path))
    return tmp_path


def recorded_as_gated(bundle_dir, hint: str = "f32", **graph_entries):
    """The opened bundle with a gated_on entry for OpenVINO at `hint` in its in-memory manifest (what
    the runtime reads once open_bundle verified it), and graph entries updated as given."""
    from rtvla_edge.runtime.gated_targets import execution_key

    bundle = open_bundle(bundle_dir)
    manifest = copy.deepcopy(bundle.manifest)
    manifest["gated_on"] = {execution_key(hint): {"target": "openvino", "report": "gates-openvino-f32.json"}}
    for graph, entry in graph_entries.items():
        manifest["graphs"][graph].update(entry)
    return dataclasses.replace(bundle, manifest=manifest)


@pytest.fixture
def without_openvino(monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # `import openvino` now raises ImportError


# --- everywhere: the provider policy and the absence of openvino --------------------------------------
def test_openvino_comes_first_and_only_cpu_may_follow_it():
    assert resolve_providers(("openvino", "cpu")) == ("OpenVINO", "CPUExecutionProvider")
    assert resolve_providers("openvino") == ("OpenVINO",)
    for order in (("cpu", "openvino"), ("openvino", "cuda"), ("openvino", "cpu", "cuda")):
        with pytest.raises(ProviderError, match="openvino runs whole graphs, so it comes first"):
            resolve_providers(order)


def test_not_installed_is_a_typed_error_saying_how_to_install(tiny_bundle, without_openvino):
    with pytest.raises(BackendUnavailableError) as info:
        DrivingRunner(recorded_as_gated(tiny_bundle), providers=("openvino", "cpu"))
    message = str(info.value)
    assert isinstance(info.value, ProviderError)
    assert message.startswith("provider 'openvino' requested, but the openvino package cannot be imported by ")
    assert sys.executable in message and "(ModuleNotFoundError: import of openvino halted" in message
    assert message.endswith("install it with pip install 'rtvla-edge[openvino]'")


def test_not_installed_with_downgrade_runs_on_onnxruntime_and_says_so(tiny_bundle, without_openvino, caplog):
    runner = DrivingRunner(recorded_as_gated(tiny_bundle), providers=("openvino", "cpu"), allow_downgrade=True,
                           threads=1, warmup=1)
    status = runner.status
    assert status.downgraded and status.backend == "onnxruntime" and status.in_use == ("CPUExecutionProvider",)
    assert status.requested == ("OpenVINO", "CPUExecutionProvider") and status.graph == "driving"
    assert "requested ['OpenVINO', 'CPUExecutionProvider'], but the session runs on onnxruntime" in status.reason
    assert "pip install 'rtvla-edge[openvino]'" in status.reason and "backend downgrade" in caplog.text


def test_openvino_targets_load_with_their_gates(own_cache):
    f32, bf16 = load_target("openvino"), load_target("openvino-bf16")
    assert f32.providers == bf16.providers == ("openvino", "cpu")
    assert f32.provider_options["openvino"]["INFERENCE_PRECISION_HINT"] == "f32"
    assert bf16.provider_options["openvino"]["INFERENCE_PRECISION_HINT"] == "bf16"
    assert f32.provider_options["openvino"]["CACHE_DIR"] == str(own_cache / "openvino")
    assert f32.graph_providers == {"decoder": ("cpu",)}
    assert f32.gate["path_max_m"] == 0.001 and bf16.gate["path_max_m"] == 0.10 and bf16.gate_reason


@pytest.mark.parametrize("extra, message", [
    ({"gate": {"path_max_m": 0.1}}, "reason ''"),
    ({"gate": {"path_mean_m": 0.1, "reason": "x"}}, "unknown \\['path_mean_m'\\]"),
    ({"gate": {"path_max_m": "0.1", "reason": "x"}}, "non-numbers \\['path_max_m'\\]"),
    ({"graph_providers": {"decoder": ["cpu", "openvino"]}}, "graph_providers.decoder: .* comes first"),
    ({"graph_providers": ["cpu"]}, "\\['graph_providers'\\] must be tables"),
])
def test_bad_openvino_target_tables_are_profile_errors(extra, message):
    with pytest.raises(ProfileError, match=message):
        target_from_dict({"name": "t", "providers": ["openvino"], **extra}, "test")


# --- where openvino is installed ------------------------------------------------------------------------
@needs_openvino
def test_f32_matches_onnxruntime_fp32_within_its_gate(gated, reference, own_cache):
    runner = openvino_runner(gated["openvino"], "openvino")
    status = runner.status
    assert (status.backend, status.in_use, status.precision, status.downgraded) == ("openvino", ("OpenVINO",), "f32", False)
    assert status.device.startswith("CPU (") and status.graph == "driving"
    report = judge("openvino", SCENES, {"driving": driving_figures(reference, plans_of(runner))},
                   load_target("openvino").gate)
    assert report.checks and all(check.passed for check in report.checks), report.failures()
    sha256 = runner.bundle.manifest["files"][runner.graph.file]
    assert any((own_cache / "openvino" / sha256).iterdir())  # the compiled model, cached under the graph's sha256


@needs_openvino
def test_bf16_hint_within_its_own_gate_and_recorded(gated, reference, own_cache):
    import openvino

    runner = openvino_runner(gated["openvino-bf16"], "openvino-bf16")
    has_bf16 = "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    assert runner.status.precision == ("bf16" if has_bf16 else "f32")  # what it compiled for, not what was asked
    figures = driving_figures(reference, plans_of(runner))
    report = judge("openvino-bf16", SCENES, {"driving": figures}, load_target("openvino-bf16").gate)
    assert all(check.passed for check in report.checks), report.failures()
    if has_bf16:  # it really ran in bf16: a trace of bf16 rounding (measured: ~1e-3 m here, f32's is ~0)
        assert figures["path_max_m"] > 1e-5


@needs_openvino
def test_lanes_on_threads_equal_serial_steps(gated, own_cache):
    runner = openvino_runner(gated["openvino"], "openvino")
    inputs = scenes()
    serial = [runner.step(*scene).path for scene in inputs]
    found = {}

    def worker(index: int) -> None:
        found[index] = [runner.step(*scene).path for scene in inputs]

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for paths in found.values():
        for got, want in zip(paths, serial):
            np.testing.assert_array_equal(got, want)


@needs_openvino
def test_language_runner_resampler_on_openvino_decoder_on_onnxruntime_by_plan(tiny_bundle, gated, reference,
                                                                              own_cache):
    onnxruntime = LanguageRunner(tiny_bundle, SessionConfig(threads=2))
    mixed = LanguageRunner(gated["openvino"], load_target("openvino").session_config(2))
    resampler, decoder = mixed.status
    assert (resampler.graph, resampler.backend, resampler.precision) == ("resampler", "openvino", "f32")
    assert (decoder.graph, decoder.backend, decoder.downgraded) == ("decoder", "onnxruntime", False)
    visual = reference["visual_tokens"][:2]
    assert token_cosine(onnxruntime.latents(visual), mixed.latents(visual))["min"] > 0.9999
    want = onnxruntime.generate(visual, max_new_tokens=6, stop_ids=()).tokens
    np.testing.assert_array_equal(mixed.generate(visual, max_new_tokens=6, stop_ids=()).tokens, want)


@needs_openvino
def test_the_kv_decoder_is_refused_on_openvino_naming_why(gated, own_cache):
    with pytest.raises(BackendUnsupportedError, match="graph 'decoder' takes a KV cache, and the KV decoder steps it "
                                                      "through onnxruntime's IO binding and OrtValues"):
        LanguageRunner(gated["openvino"], SessionConfig(providers=("openvino", "cpu")))
    runner = LanguageRunner(gated["openvino"], SessionConfig(providers=("openvino", "cpu"), allow_downgrade=True))
    assert runner.status[1].downgraded and runner.status[1].backend == "onnxruntime"
    assert runner.status[0].backend == "openvino" and not runner.status[0].downgraded


def test_a_bundle_gated_on_onnxruntime_only_is_refused_on_openvino(tiny_bundle, caplog):
    """The refusal is decided before OpenVINO is asked, so it holds with or without the package."""
    for target, hint in (("openvino", "f32"), ("openvino-bf16", "bf16")):
        options = load_target(target).provider_options
        with pytest.raises(BackendUnsupportedError) as info:
            DrivingRunner(tiny_bundle, providers=("openvino", "cpu"), session_config=SessionConfig(provider_options=options))
        assert str(info.value) == (
            f"bundle {tiny_bundle}: graph 'driving' (fp32) was never gated on OpenVINO at {hint} (the manifest's gated_on "
            f"has []; its own proof was measured on onnxruntime's kernels); derive it for that target from its fp32 "
            f"bundle: rtvla-edge quantize FP32_BUNDLE -o OUT --ckpt CKPT --precision fp32 --target {target}; run it on "
            f"onnxruntime (a target's [graph_providers] driving = [\"cpu\"]) or allow a downgrade")
    status = DrivingRunner(tiny_bundle, providers=("openvino", "cpu"), allow_downgrade=True, threads=1, warmup=0).status
    assert status.downgraded and status.backend == "onnxruntime" and "was never gated on OpenVINO at f32" in status.reason
    assert "backend downgrade" in caplog.text


def test_a_patch_rope_fused_before_per_token_position_ids_is_refused_on_openvino(tiny_bundle):
    """OpenVINO's frontend misreads RotaryEmbedding's (1,) position offset without an error; a graph
    whose manifest does not record the per-token ids is refused there even when gated."""
    old_rope = recorded_as_gated(tiny_bundle, driving={"graph_passes": [{"pass": "fuse_patch_rope", "rewrites": 4}]})
    with pytest.raises(BackendUnsupportedError, match="graph 'driving' fuses its patch RoPE with onnxruntime's \\(1,\\) "
                                                      "position offset, which OpenVINO's ONNX frontend misreads"):
        DrivingRunner(old_rope, providers=("openvino", "cpu"))


@needs_openvino
def test_the_fused_patch_rope_computes_on_openvino_what_it_computes_on_onnxruntime(tiny_bundle, tmp_path, own_cache):
    """The graph export --fuse-rope and the int8 recipe make: one graph, both backends, fp32 rounding apart
    (the (1,) offset form moved rtvla-small's attention logits 51% on OpenVINO)."""
    import onnx
    import onnxruntime as ort

    from rtvla_edge.exporters.passes import fuse_patch_rope

    model = onnx.load(str(tiny_bundle / "driving.onnx"))
    assert fuse_patch_rope(model) > 0
    fused = tmp_path / "driving.onnx"
    onnx.save(model, str(fused))
    rng = np.random.default_rng(0)
    for batch in (1, 2):
        feed = {"image": rng.integers(0, 256, (batch, 56, 112, 3), dtype=np.uint8),
                "speed": rng.uniform(0, 15, (batch, 1)).astype(np.float32),
                "target_points": rng.uniform(-10, 30, (batch, 2, 2)).astype(np.float32)}
        want = ort.InferenceSession(str(fused), providers=["CPUExecutionProvider"]).run(None, feed)
        session = open_session(fused, SessionConfig(providers=("openvino",)), sha256=f"fused-{batch}")[0]
        found = session.run([o.name for o in session.get_outputs()], feed)
        for got, expected in zip(found, want):
            np.testing.assert_allclose(got, expected, atol=1e-4, rtol=1e-4)


@needs_openvino
def test_an_int8_bundle_gated_on_openvino_runs_there_and_its_record_is_bound(tiny_bundle, tiny_ckpt, tmp_path,
                                                                            reference, own_cache):
    import json

    from rtvla_edge.core.errors import BundleIntegrityError

    result = gated_on(tiny_bundle, tiny_ckpt, tmp_path / "int8", "openvino-bf16", precision="int8")
    entry = result.manifest["gated_on"]
    assert entry == {"openvino/bf16": {"target": "openvino-bf16", "target_source": "builtin",
                                       "report": "gates-openvino-bf16.json"}}
    assert result.target_gates.passed and {c.metric for c in result.target_gates.checks} >= {
        "path_max_m", "path_max_rel", "visual_cosine_min", "latents_cosine_min"}
    assert {c.limit for c in result.target_gates.checks if c.metric == "path_max_m"} == {0.25}  # int8's, not bf16's
    report = json.loads((result.bundle / "gates-openvino-bf16.json").read_text())
    assert report["passed"] and report["key"] == "openvino/bf16" and report["openvino"]
    assert result.manifest["graphs"]["driving"]["recipe"]["measured_on"] == "openvino/bf16 + onnxruntime CPU"  # searched there
    runner = openvino_runner(result.bundle, "openvino-bf16")
    assert runner.status.backend == "openvino" and not runner.status.downgraded
    with pytest.raises(BackendUnsupportedError, match="\\(int8\\) was never gated on OpenVINO at f32 \\(the manifest's "
                                                      "gated_on has \\['openvino/bf16'\\]"):
        openvino_runner(result.bundle, "openvino")
    from click.testing import CliRunner

    from rtvla_edge.cli import main

    validated = CliRunner().invoke(main, ["validate", str(result.bundle), "--ckpt", str(tiny_ckpt), "--provider",
                                          "openvino", "--samples", "2", "--json", "--no-trained-judge"])
    # Read-only: it judges there (a pass or a gate failure, exit 3: a verdict at bf16 does not carry over
    # to f32; this one measured visual_cosine_min 0.971 at f32 against 0.98), and the runtime still refuses.
    assert validated.exit_code in (0, 3), validated.output
    checks = {c["metric"]: c["limit"] for c in json.loads(validated.stdout)["checks"]}
    assert checks["path_max_m"] == 0.25 and checks["latents_cosine_min"] == 0.99  # the int8 gates, on OpenVINO f32
    assert "the manifest's gated_on does not record openvino/f32" in validated.stdout
    manifest = json.loads((result.bundle / "manifest.json").read_text())
    manifest["gated_on"]["openvino/f32"] = manifest["gated_on"]["openvino/bf16"]  # a verdict written by hand
    (result.bundle / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleIntegrityError, match="manifest.json was modified after export"):
        openvino_runner(result.bundle, "openvino")


@needs_openvino
def test_a_graph_openvino_cannot_compile_is_a_typed_error(tmp_path, own_cache):
    graph = tmp_path / "broken.onnx"
    graph.write_bytes(b"not an onnx graph")
    with pytest.raises(BackendUnsupportedError, match="could not compile this graph on its CPU plugin"):
        open_session(graph, SessionConfig(providers=("openvino",)))


@needs_openvino
def test_a_precision_openvino_is_not_gated_for_is_refused(tiny_bundle, own_cache):
    config = SessionConfig(provider_options={"openvino": {"INFERENCE_PRECISION_HINT": "f16"}})
    with pytest.raises(ProviderError, match="INFERENCE_PRECISION_HINT 'f16': expected one of \\['f32', 'bf16'\\]"):
        DrivingRunner(tiny_bundle, providers=("openvino", "cpu"), allow_downgrade=True, session_config=config)


@needs_openvino
@pytest.mark.parametrize("target", ["openvino", "openvino-bf16"])
def test_validate_judges_the_bundle_on_the_target_by_its_gate(tiny_bundle, gated, tiny_ckpt, own_cache, target):
    import json

    from click.testing import CliRunner

    from rtvla_edge.cli import main

    for bundle, recorded in ((tiny_bundle, "does not record"), (gated[target], "records")):
        result = CliRunner().invoke(main, ["validate", str(bundle), "--ckpt", str(tiny_ckpt), "--provider", target,
                                           "--samples", "2", "--json"])
        assert result.exit_code == 0, result.output
        report = json.loads(result.stdout)
        gate = load_target(target).gate
        assert report["target"] == target and report["precision"] == target and report["passed"]
        assert {c["metric"]: c["limit"] for c in report["checks"]} == gate and all(c["passed"] for c in report["checks"])
        assert any(note.startswith(f"target {target} [gate] (driving, resampler): ") for note in report["notes"])
        hint = load_target(target).provider_options["openvino"]["INFERENCE_PRECISION_HINT"]
        assert f"the manifest's gated_on {recorded} openvino/{hint}" in " ".join(report["notes"])


@needs_openvino
def test_profile_json_names_the_backend_of_every_graph(gated, own_cache):
    from rtvla_edge.profiling.harness import ProfileOptions, run_profile

    report = run_profile(ProfileOptions(bundle=gated["openvino"], provider="openvino", warmup=0, iters=1, tokens=2,
                                        threads=1))
    graphs = {g["graph"]: g for g in report["stamp"]["graph_sessions"]["student"]}
    assert {name: g["backend"] for name, g in graphs.items()} == {
        "driving": "openvino", "resampler": "openvino", "decoder": "onnxruntime"}
    assert graphs["driving"]["precision"] == "f32" and graphs["driving"]["device"].startswith("CPU (")
    assert report["stamp"]["versions"]["openvino"]


@needs_openvino
def test_an_int8_graph_searched_on_one_backend_is_not_reused_for_another(tiny_bundle, tiny_ckpt, tmp_path, own_cache):
    """The search's node set met the budget where it was measured, so a derivation for another
    target searches again instead of copying it (--reuse-graphs)."""
    from click.testing import CliRunner

    from rtvla_edge.cli import main

    common = ["--ckpt", str(tiny_ckpt), "--samples", "2", "--no-trained-judge", "--calibration-samples", "4"]
    runner = CliRunner()
    onnxruntime = tmp_path / "int8"
    assert runner.invoke(main, ["quantize", str(tiny_bundle), "-o", str(onnxruntime), "--precision", "int8", *common]
                         ).exit_code == 0
    result = runner.invoke(main, ["quantize", str(tiny_bundle), "-o", str(tmp_path / "ov"), "--precision", "int8",
                                  "--target", "openvino", "--reuse-graphs", str(onnxruntime), *common])
    assert result.exit_code == 0, result.output
    assert (f"driving: not reused from {onnxruntime}: its search ran on onnxruntime CPU, this bundle is for "
            f"openvino/f32 + onnxruntime CPU") in result.stderr
    assert f"resampler: reused from {onnxruntime}" in result.stderr  # no search: its bytes are the same anywhere


@needs_openvino
def test_auto_on_an_openvino_target_measures_and_gates_each_candidate_there(tiny_bundle, tiny_ckpt, tmp_path, own_cache):
    from rtvla_edge.quantize.auto import choose_auto

    result, table = choose_auto(tiny_bundle, tiny_ckpt, tmp_path / "auto", max_path_error=0.25,
                                min_token_agreement=None, target="openvino-bf16", samples=2, trained_judge=False,
                                calibration_samples=4)
    rows = {(r["graph"], r["precision"]): r for r in table["rows"]}
    assert rows["driving", "fp32"]["target_figures"]["path_max_m"] <= load_target("openvino-bf16").gate["path_max_m"]
    assert rows["driving", "int8"]["target_figures"] and rows["resampler", "int8"]["target_figures"]
    assert result.manifest["gated_on"]["openvino/bf16"]["target"] == "openvino-bf16"
    if table["choice"]["driving"] == "int8":
        assert result.manifest["graphs"]["driving"]["recipe"]["measured_on"] == "openvino/bf16 + onnxruntime CPU"
    assert openvino_runner(result.bundle, "openvino-bf16").status.backend == "openvino"


def test_quantize_at_fp32_needs_a_target_of_its_own(tiny_bundle, tiny_ckpt, tmp_path):
    from click.testing import CliRunner

    from rtvla_edge.cli import main

    result = CliRunner().invoke(main, ["quantize", str(tiny_bundle), "-o", str(tmp_path / "x"), "--precision", "fp32",
                                       "--ckpt", str(tiny_ckpt)])
    assert result.exit_code == 2 and ("BUNDLE is fp32 already: pick --precision fp16, int8, int4 or auto, or gate it "
                                      "as it is on an OpenVINO target with --target openvino or openvino-bf16") in result.output
    assert not (tmp_path / "x").exists()
