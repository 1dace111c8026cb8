"""The fused decoder graph (GroupQueryAttention, skip-norms), built from weights: the same numbers as
the torch decoder at fp32 for every shape the runners feed, and a typed refusal of the one shape
GroupQueryAttention cannot take."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from rtvla_edge.core.config import DecoderConfig, TransformerConfig
from rtvla_edge.core.errors import ExportError, InputError
from rtvla_edge.exporters.decoder import decoder_spec
from rtvla_edge.exporters.fused_decoder import fused_decoder_graph
from rtvla_edge.models.decoder import Decoder
from rtvla_edge.runtime.kv_decoder import KVDecoder

VOCAB = 500
ATOL = 2e-5  # fp32 against fp32: the same sums in another order


def random_decoder(qkv_bias: bool, tied: bool, seed: int = 0) -> Decoder:
    torch.manual_seed(seed)
    cfg = DecoderConfig(TransformerConfig(hidden=64, layers=2, heads=4, kv_heads=2, ffn=96, rope_theta=10000.0,
                                          qkv_bias=qkv_bias), vocab_size=VOCAB, tie_embeddings=tied)
    decoder = Decoder(cfg).eval()
    with torch.no_grad():
        for p in decoder.parameters():  # non-trivial norms and biases too, not their init
            p.copy_(torch.randn_like(p) * 0.3 + (1.0 if p.dim() == 1 and p.shape[0] == 64 else 0.0))
    return decoder


def fused(decoder: Decoder, kept_ids=None, attention: str = "GroupQueryAttention") -> KVDecoder:
    model = fused_decoder_graph(decoder, max_positions=256, kept_ids=kept_ids)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    graph = decoder_spec(decoder.cfg, with_hidden=False, kept=None if kept_ids is None else len(kept_ids)).to_json()
    return KVDecoder(session, {**graph, "attention": attention})


def assert_cache_equal(cache, past):
    assert len(cache.values) == 2 * len(past)
    for value, reference in zip(cache.arrays(), [t for kv in past for t in kv]):
        np.testing.assert_allclose(value, reference.numpy(), atol=ATOL)


@pytest.mark.parametrize("qkv_bias,tied", [(False, True), (True, False)])
@pytest.mark.parametrize("batch,prefix,ids", [(2, 3, 4), (1, 0, 5), (2, 4, 0), (1, 1, 1)])
def test_prefill_and_steps_match_the_torch_decoder(qkv_bias, tied, batch, prefix, ids):
    decoder = random_decoder(qkv_bias, tied)
    kv = fused(decoder)
    gen = torch.Generator().manual_seed(1)
    embeds = torch.randn(batch, prefix, 64, generator=gen)
    prompt = torch.randint(0, VOCAB, (batch, ids), generator=gen)
    with torch.no_grad():
        reference, past = decoder(prompt, embeds)
    outputs, cache = kv.step(prompt.numpy(), embeds.numpy(), kv.empty_cache(batch))
    np.testing.assert_allclose(outputs["logits"], reference[:, -1].numpy(), atol=ATOL)
    assert_cache_equal(cache, past)
    for _ in range(3):  # decode steps: positions and the past come from the cache
        token = reference[:, -1].argmax(-1, keepdim=True)
        with torch.no_grad():
            reference, past = decoder(token, past_key_values=past)
        outputs, cache = kv.step(token.numpy(), kv.no_embeds(batch), cache)
        np.testing.assert_allclose(outputs["logits"], reference[:, -1].numpy(), atol=ATOL)
    assert cache.length == prefix + ids + 3
    assert_cache_equal(cache, past)


def test_several_positions_after_a_past_for_one_sequence():
    decoder = random_decoder(False, True)
    kv = fused(decoder)
    prompt = torch.randint(0, VOCAB, (1, 6), generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        _, past = decoder(prompt[:, :2])
        reference, _ = decoder(prompt[:, 2:], past_key_values=past)
    _, cache = kv.step(prompt[:, :2].numpy(), kv.no_embeds(1), kv.empty_cache(1))
    outputs, _ = kv.step(prompt[:, 2:].numpy(), kv.no_embeds(1), cache)
    np.testing.assert_allclose(outputs["logits"], reference[:, -1].numpy(), atol=ATOL)


def test_one_position_steps_and_chunks_interleave():
    """A one-position step writes its id and position into inputs bound once; a chunk binds its own:
    switching between the two, in either order and from an empty cache, keeps the torch numbers."""
    decoder = random_decoder(False, True)
    kv = fused(decoder)
    ids = torch.randint(0, VOCAB, (1, 9), generator=torch.Generator().manual_seed(4))
    cache, past = kv.empty_cache(1), None
    for chunk in (ids[:, :1], ids[:, 1:2], ids[:, 2:5], ids[:, 5:6], ids[:, 6:8], ids[:, 8:]):
        with torch.no_grad():
            reference, past = decoder(chunk, past_key_values=past)
        outputs, cache = kv.step(chunk.numpy(), kv.no_embeds(1), cache)
        np.testing.assert_allclose(outputs["logits"], reference[:, -1].numpy(), atol=ATOL)
    assert cache.length == 9
    assert_cache_equal(cache, past)


def test_several_positions_after_a_past_for_a_batch_step_each_sequence_alone():
    """GroupQueryAttention refuses them for a batch; on the CPU the shared buffers' rows let each
    sequence take its step alone, with torch's numbers."""
    decoder = random_decoder(False, True)
    kv = fused(decoder)
    ids = torch.randint(0, VOCAB, (2, 5), generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        _, past = decoder(ids[:, :2])
        reference, past = decoder(ids[:, 2:], past_key_values=past)
    _, cache = kv.step(ids[:, :2].numpy(), kv.no_embeds(2), kv.empty_cache(2))
    outputs, cache = kv.step(ids[:, 2:].numpy(), kv.no_embeds(2), cache)
    np.testing.assert_allclose(outputs["logits"], reference[:, -1].numpy(), atol=ATOL)
    assert_cache_equal(cache, past)


def test_several_positions_after_a_past_for_a_batch_without_shared_buffers_is_a_typed_error():
    """Where the cache is onnxruntime's own values (a GPU's), there are no rows to step alone."""
    kv = fused(random_decoder(False, True))
    kv.shares_buffers = False  # as on a GPU provider
    _, cache = kv.step(np.zeros((2, 2), np.int64), kv.no_embeds(2), kv.empty_cache(2))
    with pytest.raises(InputError) as err:
        kv.step(np.zeros((2, 3), np.int64), kv.no_embeds(2), cache)
    assert str(err.value) == (
        "decoder step: 3 new positions after a past of 2 for a batch of 2; this bundle's decoder "
        "(GroupQueryAttention) takes several positions after a past only for a batch of 1: feed one "
        "position at a time or one sequence at a time")


def test_a_pruned_head_gives_the_kept_columns_of_the_full_logits():
    decoder = random_decoder(False, True)
    kept = tuple(range(0, VOCAB, 7))
    full, pruned = fused(decoder), fused(decoder, kept_ids=kept)
    token_ids = np.array([[0, 7, 14]], np.int64)  # kept ids: positions 0, 1, 2 of `kept`
    out_full, _ = full.step(token_ids, full.no_embeds(1), full.empty_cache(1))
    out_pruned, _ = pruned.step(token_ids // 7, pruned.no_embeds(1), pruned.empty_cache(1))
    np.testing.assert_allclose(out_pruned["logits"], out_full["logits"][:, list(kept)], atol=ATOL)


def test_positions_beyond_the_rotary_table_are_not_silently_wrapped():
    """The cos/sin tables cover max_positions; the runner caps generation there (check_new_tokens),
    and onnxruntime itself refuses a longer sequence rather than reading past the table."""
    decoder = random_decoder(False, True)
    model = fused_decoder_graph(decoder, max_positions=4)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    kv = KVDecoder(session, {**decoder_spec(decoder.cfg, with_hidden=False).to_json(), "attention": "GroupQueryAttention"})
    _, cache = kv.step(np.zeros((1, 4), np.int64), kv.no_embeds(1), kv.empty_cache(1))
    with pytest.raises(RuntimeError, match="cos_cache dimension 0 shall not be less than total_sequence_length"):
        kv.step(np.zeros((1, 1), np.int64), kv.no_embeds(1), cache)


def test_a_fused_cache_is_written_in_place_grows_and_refuses_a_second_step():
    """On the CPU the fused decoder's past and present are one buffer: stepping twice from one
    cache would read positions the first step wrote, so it is refused; a cache outgrowing its
    buffers is copied into bigger ones, and every logit stays the torch decoder's."""
    decoder = random_decoder(False, True)
    kv = fused(decoder)
    assert kv.shares_buffers
    kv.reserve(1, 3)  # the first buffers hold 64 positions (MIN_SHARED_CAPACITY): 70 outgrow them
    prompt = torch.randint(0, VOCAB, (1, 60), generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        reference, past = decoder(prompt)
    outputs, cache = kv.step(prompt.numpy(), kv.no_embeds(1), kv.empty_cache(1))
    first = cache
    for _ in range(10):
        token = reference[:, -1].argmax(-1, keepdim=True)
        with torch.no_grad():
            reference, past = decoder(token, past_key_values=past)
        outputs, cache = kv.step(token.numpy(), kv.no_embeds(1), cache)
        # 70 positions of sums in another order: logits of magnitude ~2 differ by up to 2.5e-5
        np.testing.assert_allclose(outputs["logits"], reference[:, -1].numpy(), atol=1e-4)
    assert cache.length == 70 and cache.shared.capacity == 128
    assert_cache_equal(cache, past)
    with pytest.raises(InputError) as err:
        kv.step(np.zeros((1, 1), np.int64), kv.no_embeds(1), first)
    assert str(err.value) == (
        "decoder step: this cache holds 60 positions but its buffers were since extended to 70; a fused "
        "decoder's cache is written in place, so step from the cache the last step returned (or start from "
        "empty_cache)")


def test_a_steps_logits_are_not_overwritten_by_the_next_step():
    """The shared cache keeps one IO binding; each step's logits must still be its own array
    (greedy decoding and the gates keep every step's logits)."""
    kv = fused(random_decoder(False, True))
    first, cache = kv.step(np.array([[1, 2, 3]]), kv.no_embeds(1), kv.empty_cache(1))
    kept = first["logits"].copy()
    second, _ = kv.step(np.array([[4]]), kv.no_embeds(1), cache)
    assert not np.shares_memory(first["logits"], second["logits"])
    np.testing.assert_array_equal(first["logits"], kept)


def test_a_quantized_heads_logits_come_straight_from_its_matmul():
    """quantize_decoder lets the 4-bit LM head write `logits` (B, 1, V) itself: no Reshape copies the
    vocabulary-wide row after it, and the logits are bit for bit those of the flatten/unflatten form."""
    from rtvla_edge.exporters.fused_decoder import head_writes_logits
    from rtvla_edge.quantize.language import DECODER_RECIPES, quantize_decoder, quantize_weights

    decoder = random_decoder(False, True)
    rewritten, _ = quantize_decoder(decoder, 4, max_positions=64)
    producer = {o: n for n in rewritten.graph.node for o in n.output}
    assert producer["logits"].op_type == "MatMulNBits"
    assert producer[producer["logits"].input[0]].op_type == "Slice"  # the last position, (B, 1, D)
    plain = fused_decoder_graph(decoder, max_positions=64)
    quantize_weights(plain, 4, **DECODER_RECIPES[4])
    graph = {**decoder_spec(decoder.cfg, with_hidden=False).to_json(), "attention": "GroupQueryAttention"}
    logits = []
    for model in (rewritten, plain):
        kv = KVDecoder(ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]), graph)
        outputs, cache = kv.step(np.array([[1, 2, 3], [4, 5, 6]]), kv.no_embeds(2), kv.empty_cache(2))
        step, _ = kv.step(np.array([[7], [8]]), kv.no_embeds(2), cache)
        logits.append((outputs["logits"], step["logits"]))
    for ours, reference in zip(*logits):
        np.testing.assert_array_equal(ours, reference)
    with pytest.raises(ExportError) as err:
        head_writes_logits(rewritten)  # applied twice: the head no longer sits between two Reshapes
    assert str(err.value) == ("fused decoder graph: expected Reshape -> MatMulNBits -> Reshape -> logits at the LM "
                              "head, found SkipSimplifiedLayerNormalization -> Slice -> MatMulNBits")


def test_a_teacher_decoder_built_fused_equals_the_traced_graph(tmp_path):
    """The teacher's decoder (Qwen2's form: q/k/v biases, an untied head, hidden_states out) written
    both ways: traced, as export wrote it before, and built fused, as it writes it now. Greedy tokens
    exactly, logits and hidden states at fp32 tolerance, through a prefill of embeddings and ids, 12
    decode steps and a batch's query pass after the cache (GroupQueryAttention's one-sequence path)."""
    from rtvla_edge.exporters.decoder import DecoderGraph, decoder_example
    from rtvla_edge.exporters.onnx_graph import export_graph
    from rtvla_edge.runtime.language import greedy

    decoder = random_decoder(qkv_bias=True, tied=False)
    spec = decoder_spec(decoder.cfg, with_hidden=True)
    export_graph(DecoderGraph(decoder, with_hidden=True), decoder_example(decoder.cfg), [t.name for t in spec.inputs],
                 spec, tmp_path, 18, {})
    cpu = ["CPUExecutionProvider"]
    traced = KVDecoder(ort.InferenceSession(str(tmp_path / "decoder.onnx"), providers=cpu), spec.to_json())
    built = fused_decoder_graph(decoder, max_positions=256, with_hidden=True)
    fused_kv = KVDecoder(ort.InferenceSession(built.SerializeToString(), providers=cpu),
                         {**spec.to_json(), "attention": "GroupQueryAttention"})
    assert fused_kv.shares_buffers and not traced.shares_buffers

    gen = torch.Generator().manual_seed(5)
    embeds = torch.randn(2, 6, 64, generator=gen).numpy()
    prompt = torch.randint(0, VOCAB, (2, 3), generator=gen).numpy()
    queries = torch.randn(2, 5, 64, generator=gen).numpy()
    runs = []
    for kv in (traced, fused_kv):
        state = {"cache": kv.empty_cache(2), "ids": prompt, "embeds": embeds, "hidden": []}

        def next_logits(last, kv=kv, state=state):
            if last is not None:
                state["ids"], state["embeds"] = last[:, None], kv.no_embeds(2)
            outputs, state["cache"] = kv.step(state["ids"], state["embeds"], state["cache"])
            state["hidden"].append(outputs["hidden_states"][:, -1])
            return outputs["logits"]

        result = greedy(next_logits, 2, 12, (), return_logits=True)
        _, state["cache"] = kv.step(result.tokens[:, -1:], kv.no_embeds(2), state["cache"])
        query_pass, _ = kv.step(np.zeros((2, 0), np.int64), queries, state["cache"])
        runs.append((result, np.stack(state["hidden"], axis=1), query_pass["hidden_states"]))
    (ref, ref_hidden, ref_queries), (ours, our_hidden, our_queries) = runs
    np.testing.assert_array_equal(ours.tokens, ref.tokens)
    assert len(set(ref.tokens[0].tolist())) > 3  # a trajectory, not one repeated id
    np.testing.assert_allclose(ours.step_logits, ref.step_logits, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(our_hidden, ref_hidden, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(our_queries, ref_queries, atol=1e-4, rtol=1e-4)


def test_a_teacher_decoder_gqa_cannot_run_is_traced_and_says_why(tmp_path):
    from rtvla_edge.exporters.teacher import write_decoder

    torch.manual_seed(0)
    cfg = DecoderConfig(TransformerConfig(hidden=32, layers=1, heads=4, kv_heads=2, ffn=48, rope_theta=10000.0,
                                          qkv_bias=True), vocab_size=VOCAB, tie_embeddings=False)
    spec = decoder_spec(cfg, with_hidden=True)
    write_decoder(Decoder(cfg).eval(), spec, tmp_path, 18, {})
    assert "attention" not in spec.metadata
    assert spec.metadata["attention_why_traced"] == ("GroupQueryAttention needs a head_dim that is a multiple of 16, "
                                                     "this decoder's is 8")
    ops = {n.op_type for n in onnx.load(str(tmp_path / "decoder.onnx")).graph.node}
    assert "GroupQueryAttention" not in ops
