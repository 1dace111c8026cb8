"""Export of the tiny SimLingo-shaped teacher: parity, graph contracts, length-0 ids, external data."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from rtvla_edge.core.errors import InputError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.exporters.bundle import export_bundle
from rtvla_edge.models.checkpoint import init_checkpoint
from rtvla_edge.models.teacher import speed_text_ids
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.teacher import TeacherRunner


GRAPHS = ("prefix.onnx", "decoder.onnx", "waypoint_heads.onnx")


@pytest.fixture(scope="module")
def teacher_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("teacher") / "simlingo-tiny.pt"
    return path, init_checkpoint("simlingo-tiny", path, seed=0).model


@pytest.fixture(scope="module")
def teacher_export(tmp_path_factory, teacher_ckpt):
    return export_bundle(teacher_ckpt[0], tmp_path_factory.mktemp("bundles") / "teacher", samples=2)


@pytest.fixture(scope="module")
def runner(teacher_export):
    return TeacherRunner(open_bundle(teacher_export.bundle))


@pytest.fixture(scope="module")
def scene(teacher_ckpt):
    return {k: v.numpy() for k, v in teacher_ckpt[1].example_inputs(batch=2, seed=5).items()}


def test_tiny_teacher_passes_parity(teacher_export):
    report = teacher_export.report
    assert report.passed, report.failures()
    names = {o.name for o in report.outputs}
    assert {"prefix_embeds", "query_embeds", "path", "speed_waypoints", "logits", "path after commentary",
            "speed_waypoints after commentary", "hidden states per step (KV cache vs recompute)",
            "keys and values, every layer and position (KV cache vs recompute)",
            "path after commentary (KV cache vs recompute)"} <= names
    for o in report.outputs:
        assert o.max_abs <= 1e-4, o
    assert report.checks["commentary_ids (prefix graph vs torch)"].equal
    assert report.checks["driving_ids (prefix graph vs torch)"].equal
    tokens = report.checks["greedy tokens (onnxruntime vs torch)"]
    assert tokens.equal and tokens.compared >= 16


def test_manifest_lists_every_graph_with_its_io(teacher_export):
    bundle = teacher_export.bundle
    manifest = json.loads((bundle / "manifest.json").read_text())
    graphs = manifest["graphs"]
    assert set(graphs) == {"prefix", "decoder", "waypoint_heads"}
    io = {name: ([t["name"] for t in g["inputs"]], [t["name"] for t in g["outputs"]]) for name, g in graphs.items()}
    assert io["prefix"] == (["image", "speed", "target_points"],
                            ["prefix_embeds", "commentary_ids", "driving_ids", "query_embeds"])
    assert io["decoder"][0][:4] == ["input_ids", "inputs_embeds", "attention_mask", "position_ids"]
    assert io["decoder"][1] == ["logits", "present.0.key", "present.0.value", "present.1.key", "present.1.value",
                                "hidden_states"]
    assert io["waypoint_heads"] == (["query_hidden_states"], ["path", "speed_waypoints"])
    prefix = {t["name"]: t for t in graphs["prefix"]["inputs"] + graphs["prefix"]["outputs"]}
    assert prefix["image"]["shape"] == ["batch", 56, 112, 3] and prefix["speed"]["unit"] == "m/s"
    assert prefix["prefix_embeds"]["shape"] == ["batch", 10, 32]  # 2 tiles x 4 tokens + 2 target points
    assert prefix["commentary_ids"]["shape"] == ["batch", "commentary_length"]
    assert graphs["prefix"]["speed_text"]["integer_digits"] == 2
    assert graphs["waypoint_heads"]["after_commentary_ids"] == [12149, 7706, 25]
    for name in GRAPHS + ("parity.json",):
        assert manifest["files"][name] == sha256_file(bundle / name)
    assert all(not g["external_data"] for g in graphs.values())  # far below the threshold
    assert manifest["parity"]["passed"] is True


@pytest.mark.parametrize("name", ("prefix.onnx", "waypoint_heads.onnx"))
def test_traced_graphs_pass_the_full_onnx_checker(teacher_export, name):
    onnx.checker.check_model(str(teacher_export.bundle / name), full_check=True)


def test_the_decoder_is_built_fused_and_the_manifest_says_so(teacher_export):
    """onnx.checker knows no onnxruntime contrib op (SimplifiedLayerNormalization sits in the default
    domain), so the fused decoder is proven by parity; here: it is the fused form, and described as one."""
    from rtvla_edge.exporters.fused_decoder import FUSED_ATTENTION, FUSED_MASK

    entry = teacher_export.manifest["graphs"]["decoder"]
    assert entry["attention"] == FUSED_ATTENTION
    assert next(t for t in entry["inputs"] if t["name"] == "attention_mask")["description"] == FUSED_MASK
    ops = [n.op_type for n in onnx.load(str(teacher_export.bundle / "decoder.onnx")).graph.node]
    assert ops.count("GroupQueryAttention") == entry["num_layers"] and "Softmax" not in ops


def test_decoder_weights_are_stored_once(teacher_export, teacher_ckpt):
    model = onnx.load(str(teacher_export.bundle / "decoder.onnx"))
    # the fused graph's rotary cos/sin tables and small constants are not weights
    stored = sum(int(np.prod(t.dims)) for t in model.graph.initializer if not t.name.startswith(("rotary.", "const.")))
    assert stored <= sum(p.numel() for p in teacher_ckpt[1].llm.parameters())
    vocab_sized = [t.name for t in model.graph.initializer if 151655 in t.dims]
    assert len(vocab_sized) == 2, vocab_sized  # the embedding and the untied LM head, once each
    prefix = onnx.load(str(teacher_export.bundle / "prefix.onnx"))
    assert not [t.name for t in prefix.graph.initializer if 151655 in t.dims]  # no LLM weights in the prefix


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("past", [0, 1, 17])
@pytest.mark.parametrize("ids, prefix", [(15, 8), (1, 0), (0, 30)])  # prefill, decode step, the query pass
def test_decoder_matches_torch_at_any_batch_past_and_length(runner, teacher_ckpt, batch, past, ids, prefix):
    """Through the runner's KVDecoder, as the teacher runs it: the fused graph takes several positions
    after a past for one sequence at a time, and the decoder steps a batch's sequences alone there."""
    llm, kv = teacher_ckpt[1].llm, runner.kv
    rng = np.random.default_rng(past * 100 + ids + batch)
    history = rng.integers(0, 151655, (batch, past))
    new_ids = rng.integers(0, 151655, (batch, ids))
    embeds = rng.normal(size=(batch, prefix, kv.hidden)).astype(np.float32)
    cache = kv.empty_cache(batch)
    with torch.no_grad():
        torch_past = llm(torch.from_numpy(history))[1] if past else None
        hidden, _ = llm.hidden_states(torch.cat([torch.from_numpy(embeds), llm.embed_tokens(torch.from_numpy(new_ids))],
                                                dim=1), past_key_values=torch_past)
    if past:
        _, cache = kv.step(history, kv.no_embeds(batch), cache)
    outputs, cache = kv.step(new_ids, embeds, cache)
    assert outputs["logits"].shape == (batch, 151655)
    assert cache.length == past + prefix + ids
    assert outputs["hidden_states"].shape == (batch, prefix + ids, kv.hidden)
    np.testing.assert_allclose(outputs["hidden_states"], hidden.numpy(), atol=1e-5, rtol=1e-4)


def test_as_shipped_and_kv_cached_commentary_are_identical(runner, scene):
    shipped = runner.explain(**scene, max_new_tokens=12, use_cache=False, stop_ids=())
    cached = runner.explain(**scene, max_new_tokens=12, use_cache=True, stop_ids=())
    assert cached.tokens.shape == (2, 12)
    np.testing.assert_array_equal(shipped.tokens, cached.tokens)
    np.testing.assert_allclose(shipped.path, cached.path, atol=1e-5)
    np.testing.assert_allclose(shipped.speed_waypoints, cached.speed_waypoints, atol=1e-5)
    for result in (shipped, cached):
        assert result.prefix_ms > 0 and result.prefill_ms > 0 and result.waypoints_ms > 0
        assert len(result.token_ms) == 11
    driving = runner.driving(**scene)
    assert driving.path.shape == (2, 20, 2) and driving.speed_waypoints.shape == (2, 10, 2)
    assert not np.allclose(driving.path, cached.path)  # the waypoint pass sees the commentary


def test_explain_without_tokens_runs_the_waypoint_pass_alone(runner, scene, teacher_ckpt):
    inputs = {k: torch.from_numpy(v) for k, v in scene.items()}
    _, expected = teacher_ckpt[1].explain(**inputs, max_new_tokens=0, use_cache=True)
    for use_cache in (True, False):
        result = runner.explain(**scene, max_new_tokens=0, use_cache=use_cache)
        assert result.tokens.shape == (2, 0)
        np.testing.assert_allclose(result.path, expected["path"].numpy(), atol=1e-5)


def test_teacher_runtime_never_imports_torch():
    import subprocess
    import sys

    code = "import sys, rtvla_edge.runtime.teacher; assert 'torch' not in sys.modules, 'torch was imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("speeds", [[[5.3]], [[12.34]], [[0.0], [99.94]], [[9.96], [3.05]]])
def test_prefix_graph_spells_speed_as_the_model_does(runner, scene, teacher_ckpt, speeds):
    """One integer digit unless a sample of the batch needs two, as `speed_text_ids` pads."""
    speed = np.asarray(speeds, np.float32)
    batch = len(speed)
    out = runner.prefix(scene["image"][:batch], speed, scene["target_points"][:batch])
    for name, commentary in (("commentary_ids", True), ("driving_ids", False)):
        expected = teacher_ckpt[1].prompt_ids(torch.from_numpy(speed), commentary=commentary).numpy()
        np.testing.assert_array_equal(out[name], expected)
    assert out["driving_ids"].shape[1] == speed_text_ids(torch.from_numpy(speed)).shape[1] + 12


@pytest.mark.parametrize("speed", [99.96, 150.0, -0.2, float("nan")])
def test_runner_refuses_speeds_the_graph_cannot_spell(runner, scene, speed):
    with pytest.raises(InputError, match=r"speed: expected finite values in \[0, 99\.9\] m/s"):
        runner.driving(scene["image"][:1], np.array([[speed]], np.float32), scene["target_points"][:1])


def test_external_data_path_is_hashed_and_passes_parity(tmp_path, teacher_ckpt, monkeypatch):
    import rtvla_edge.exporters.onnx_graph as onnx_graph

    monkeypatch.setattr(onnx_graph, "EXTERNAL_DATA_THRESHOLD", 5_000_000)  # the 39 MB decoder only
    result = export_bundle(teacher_ckpt[0], tmp_path / "bundle", samples=1)
    assert result.report.passed, result.report.failures()
    bundle = result.bundle
    graphs = result.manifest["graphs"]
    assert graphs["decoder"]["external_data"] == ["decoder.onnx.data"]
    assert not graphs["prefix"]["external_data"] and not graphs["waypoint_heads"]["external_data"]
    data = bundle / "decoder.onnx.data"
    assert data.stat().st_size > 38e6 and (bundle / "decoder.onnx").stat().st_size < 1e6
    assert result.manifest["files"]["decoder.onnx.data"] == sha256_file(data)
    assert data.stat().st_mode == (bundle / "decoder.onnx").stat().st_mode  # not onnx's owner-only 0600
    TeacherRunner(open_bundle(bundle))  # the hashes and the graph's own external-data locations verify, and it loads


@pytest.mark.parametrize("part, failing", [
    # The vision tower: caught at the prefix graph, whose output every mode then starts from.
    ("vision_model", {"prefix_embeds"}),
    # The decoder: the prefix agrees, and every mode downstream of the shared prefix disagrees.
    ("llm", {"path", "speed_waypoints", "logits"}),
])
def test_parity_from_one_shared_prefix_still_catches_a_wrong_part(teacher_export, teacher_ckpt, part, failing):
    """teacher_parity runs the prefix once per side and feeds it to every mode: a bundle that
    disagrees with the checkpoint in any part must still fail where that part acts."""
    import copy

    model = copy.deepcopy(teacher_ckpt[1])
    with torch.no_grad():
        for param in getattr(model, part).parameters():
            param.add_(torch.randn_like(param) * 0.05, alpha=1.0)
    report = parity_of(model, teacher_export.bundle, tokens=4)
    assert not report.passed
    failed = {o.name for o in report.outputs if not o.passed}
    assert failing <= failed, failed
    if part == "llm":
        assert "prefix_embeds" not in failed and "query_embeds" not in failed


def test_one_recompute_stands_for_every_step_of_simlingo_as_shipped(runner, scene):
    """Parity's KV-cache check feeds the whole sequence once; SimLingo as shipped feeds it at every
    step. Every shipped step's hidden state is the one pass's at that position, and the shipped run's
    last pass is that pass: so the one pass proves what the per-step passes would."""
    prefix = runner.prefix(**scene)
    shipped = runner.explain_from_prefix(prefix, 6, use_cache=False, stop_ids=(), return_states=True)
    cached = runner.explain_from_prefix(prefix, 6, use_cache=True, stop_ids=(), return_states=True)
    np.testing.assert_array_equal(shipped.tokens, cached.tokens)
    recomputed = runner.recompute(prefix, cached.tokens)
    first = prefix["prefix_embeds"].shape[1] + prefix["commentary_ids"].shape[1] - 1
    assert shipped.states.step_hidden.shape == (2, 6, runner.kv.hidden)
    np.testing.assert_allclose(recomputed.text_hidden[:, first:first + 6], shipped.states.step_hidden, atol=1e-5)
    np.testing.assert_allclose(cached.states.step_hidden, shipped.states.step_hidden, atol=1e-5)
    for ours, theirs in zip(recomputed.cache, shipped.states.cache):
        np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_array_equal(recomputed.path, shipped.path)


@pytest.mark.parametrize("corrupt, failing", [
    ("cache", "keys and values, every layer and position (KV cache vs recompute)"),
    ("step_hidden", "hidden states per step (KV cache vs recompute)"),
])
def test_the_one_pass_kv_check_catches_one_wrong_position(runner, scene, corrupt, failing):
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.validate.teacher_parity import kv_cache_against_recompute

    prefix = runner.prefix(**scene)
    cached = runner.explain_from_prefix(prefix, 5, use_cache=True, stop_ids=(), return_states=True)
    if corrupt == "cache":
        cached.states.cache[3][1, 0, -40] += 1e-2  # one key vector of one layer, at a commentary position
    else:
        cached.states.step_hidden[0, 2] += 1e-2
    reports = kv_cache_against_recompute(runner, prefix, cached, load_profile("simlingo-tiny").tolerance("fp32"))
    assert {r.name for r in reports if not r.passed} == {failing}


def parity_of(model, bundle, tokens: int):
    """teacher parity of `bundle` against `model`, on one synthetic scene, as export runs it."""
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.validate.parity_runs import driving_feed
    from rtvla_edge.validate.teacher_parity import teacher_parity, teacher_references

    opened = open_bundle(bundle)
    references = teacher_references(model, driving_feed(opened, 1, None), tokens)
    return teacher_parity(references, opened, load_profile("simlingo-tiny").tolerance("fp32"))


def test_a_stop_id_run_is_reused_only_when_no_stop_id_occurs(teacher_export, teacher_ckpt):
    """Each side's explain with stop ids is its stop-disabled run exactly when that run holds no stop
    id: then it stands for it, and the report says so; when one occurs (here: the checkpoint's stop
    ids replaced by its first greedy token) both sides run it and it is compared on its own."""
    import copy
    import dataclasses

    from rtvla_edge.validate.teacher_parity import STOP_CHECK

    report = teacher_export.report
    why = (f"not run: no stop id {list(teacher_ckpt[1].cfg.language.stop_ids)} among this side's 32 stop-disabled "
           f"greedy tokens, so with stopping on it decodes exactly that run, which stands for it")
    assert report.reused == {"torch explain with stop ids": why, "onnxruntime explain with stop ids": why}
    assert report.checks[STOP_CHECK].equal and report.checks[STOP_CHECK].compared == 32

    model = copy.deepcopy(teacher_ckpt[1])
    first = report.checks["greedy tokens (onnxruntime vs torch)"].reference_head[0]
    model.cfg = dataclasses.replace(model.cfg, language=dataclasses.replace(model.cfg.language, stop_ids=(first,)))
    stopping = parity_of(model, teacher_export.bundle, tokens=6)
    assert stopping.passed, stopping.failures()
    assert stopping.reused == {}
    assert stopping.checks[STOP_CHECK].equal and stopping.checks[STOP_CHECK].compared == 1  # stopped at its first token
    assert {"path after commentary with stop ids", "speed_waypoints after commentary with stop ids"} <= {
        o.name for o in stopping.outputs}


def test_export_drops_the_teachers_torch_weights_before_onnxruntime_opens_them(teacher_ckpt, tmp_path, monkeypatch):
    """Held once at a time: when the bundle's first onnxruntime session opens, the torch model is gone."""
    import gc
    import weakref

    import rtvla_edge.runtime.teacher as runtime_teacher
    from rtvla_edge.models import checkpoint as checkpoint_module

    loaded_models = []
    real_load = checkpoint_module.load_checkpoint

    def tracked_load(*args, **kwargs):
        loaded = real_load(*args, **kwargs)
        loaded_models.append(weakref.ref(loaded.model))
        return loaded

    alive_at_open = []
    real_runner = runtime_teacher.TeacherRunner.__init__

    def tracked_runner(self, *args, **kwargs):
        gc.collect()
        alive_at_open.append([ref() is not None for ref in loaded_models])
        real_runner(self, *args, **kwargs)

    monkeypatch.setattr("rtvla_edge.exporters.bundle.load_checkpoint", tracked_load)
    monkeypatch.setattr(runtime_teacher.TeacherRunner, "__init__", tracked_runner)
    result = export_bundle(teacher_ckpt[0], tmp_path / "bundle", samples=1)
    assert result.report.passed
    assert alive_at_open == [[False]]
