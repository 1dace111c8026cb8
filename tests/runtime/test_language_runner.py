"""LanguageRunner and KVDecoder: KV stays in onnxruntime values, caches are immutable, inputs are checked,
and on a GPU the cache lives on the device."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from rtvla_edge.core.errors import InputError
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.session import SessionConfig


@pytest.fixture(scope="module")
def runner(tiny_bundle):
    return LanguageRunner(open_bundle(tiny_bundle), SessionConfig(threads=1))


@pytest.fixture(scope="module")
def visual(runner):
    return np.random.default_rng(7).normal(size=(2, *runner.visual_shape)).astype(np.float32)


def test_the_cache_is_onnxruntime_values_and_steps_do_not_change_it(runner, visual):
    kv = runner.kv
    latents = runner.latents(visual)
    outputs, cache = kv.step(runner.prompt(2), latents, kv.empty_cache(2))
    assert all(isinstance(value, ort.OrtValue) for value in cache.values)  # never copied out to numpy
    assert cache.length == latents.shape[1] + len(runner.prompt_ids)
    before = [value.numpy().copy() for value in cache.values]
    token = outputs["logits"].argmax(-1)[:, None]
    first, longer = kv.step(token, kv.no_embeds(2), cache)
    again, _ = kv.step(token, kv.no_embeds(2), cache)  # the same cache, reused
    np.testing.assert_array_equal(first["logits"], again["logits"])
    for value, old in zip(cache.values, before):
        np.testing.assert_array_equal(value.numpy(), old)
    assert longer.length == cache.length + 1


def test_cached_steps_equal_recomputation_and_logits_are_stable_views(runner, visual):
    commentary = runner.generate(visual, 8, stop_ids=(), return_logits=True)
    latents = runner.latents(visual)
    for t in range(commentary.tokens.shape[1]):
        recomputed = runner.logits_without_cache(latents, commentary.tokens[:, :t])
        np.testing.assert_allclose(commentary.step_logits[:, t], recomputed, atol=1e-4, rtol=1e-3)
    np.testing.assert_array_equal(commentary.step_logits.argmax(-1), commentary.tokens)
    assert len(commentary.token_ms) == 7 and commentary.prefill_ms > 0


def test_stop_ids_end_generation_and_repeat_after_a_sample_stops(runner, visual):
    free = runner.generate(visual, 6, stop_ids=())
    stop = int(free.tokens[0, 2])  # make sample 0's third token a stop id
    stopped = runner.generate(visual, 6, stop_ids=(stop,))
    row = stopped.tokens[0].tolist()
    first = row.index(stop)
    assert first <= 2 and all(t == stop for t in row[first:])
    assert stopped.sequences()[0] == row[:first]


@pytest.mark.parametrize("value, message", [
    ([[0.0]], "visual_tokens: expected a numpy array"),
    (np.zeros((1, 32, 64), np.int64), "visual_tokens: expected floats, found dtype int64"),
    (np.zeros((32, 64), np.float32), "visual_tokens: expected shape (B, 32, 64) with B >= 1, found (32, 64)"),
    (np.zeros((1, 31, 64), np.float32), "found (1, 31, 64)"),
    (np.full((1, 32, 64), np.nan, np.float32), "visual_tokens: expected finite values, found NaN or inf"),
])
def test_bad_visual_tokens_are_typed_errors(runner, value, message):
    with pytest.raises(InputError) as info:
        runner.generate(value, 2)
    assert message in str(info.value)


def test_max_new_tokens_must_be_a_count(runner, visual):
    with pytest.raises(InputError, match=r"max_new_tokens: expected an int >= 0, found -1"):
        runner.generate(visual, -1)
    assert runner.generate(visual, 0).tokens.shape == (2, 0)


@pytest.mark.skipif("CUDAExecutionProvider" not in ort.get_available_providers(),
                    reason="needs onnxruntime with CUDA (this one has "
                           f"{ort.get_available_providers()}): the device-resident KV path is GPU-only")
def test_on_cuda_the_cache_stays_on_the_device_and_tokens_match_cpu(tiny_bundle, runner, visual):
    gpu = LanguageRunner(open_bundle(tiny_bundle), SessionConfig(providers=("cuda",)))
    assert gpu.kv.device == ("cuda", 0)
    _, cache = gpu.kv.step(gpu.prompt(2), gpu.latents(visual), gpu.kv.empty_cache(2))
    assert {value.device_name() for value in cache.values} == {"cuda"}
    cpu_tokens = runner.generate(visual, 12, stop_ids=()).tokens
    np.testing.assert_array_equal(gpu.generate(visual, 12, stop_ids=()).tokens, cpu_tokens)
