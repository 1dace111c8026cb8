"""A pruned vocabulary composes with the precision ladder: the int4 decoder quantizes the (K, D) head.

The int4 bundle is derived from the pruned fp32 bundle (`quantize_bundle`, as `rtvla-edge quantize`
and `export --vocab ... --precision int4` do). Its language gates are judged against the fp32
checkpoint's head restricted to the kept ids: the pruned bundle's own contract.
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from rtvla_edge.exporters.decoder import lm_head
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.validate.parity_runs import PARITY_TOKENS
from tests.vocab.conftest import SAMPLES


@pytest.fixture(scope="module")
def int4(pruned, tiny_ckpt, tmp_path_factory):
    from rtvla_edge.quantize.bundle import quantize_bundle

    return quantize_bundle(pruned.bundle, tmp_path_factory.mktemp("int4") / "bundle", precision="int4",
                           checkpoint=tiny_ckpt, samples=SAMPLES, trained_judge=False)


def test_the_int4_decoder_quantizes_the_pruned_head_and_serves_the_lookup_from_it(int4, constructed):
    _, vocab, _ = constructed
    model = onnx.load(int4.bundle / "decoder.onnx")
    head, weight = lm_head(model)
    attrs = {a.name: a.i for a in head.attribute}
    assert head.op_type == "MatMulNBits" and attrs["N"] == len(vocab) and attrs["bits"] == 4
    lookups = [n for n in model.graph.node if "input_ids" in n.input and n.op_type.startswith("Gather")]
    assert [n.op_type for n in lookups] == ["GatherBlockQuantized"]
    assert lookups[0].input[0].startswith(head.input[1])  # the head's own 4-bit bytes, reshaped as rows
    assert not any(init.dims and init.dims[0] == 151655 for init in model.graph.initializer)
    assert int4.manifest["language"]["vocab"] == open_bundle(int4.bundle).language["vocab"]
    assert int4.manifest["graph_precisions"]["decoder"] == "int4"


def test_int4_pruned_commentary_is_real_kept_ids_and_gated_against_the_restricted_head(int4, constructed, student,
                                                                                      visual_tokens):
    from rtvla_edge.validate.gates import greedy_agreement

    _, vocab, _ = constructed
    runner = LanguageRunner(open_bundle(int4.bundle))
    tokens = runner.generate(visual_tokens.numpy(), PARITY_TOKENS, stop_ids=()).tokens
    assert set(tokens.flatten()) <= set(vocab.ids)
    restricted = student.explain(visual_tokens, PARITY_TOKENS, stop_ids=(), keep_ids=torch.tensor(vocab.ids)).tokens
    expected = greedy_agreement(restricted.numpy(), tokens)
    assert int4.gates.figures["decoder"]["greedy_agreement"] == pytest.approx(expected)
    decoder = int4.gates.figures["decoder"]
    # The held-out text, teacher-forced through the pruned decoder against the restricted fp32 head:
    # every kept token of the text is a position; those outside the vocabulary are counted, not hidden.
    assert decoder["positions"] > 0 and decoder["text_tokens_dropped"] >= 0
    assert np.isfinite(decoder["kl_mean"]) and 0 <= decoder["same_top1"] <= 1
