"""`export --vocab`: the pruned decoder graph, the exactness contract, the runner's ids, bad input.

The vocabulary here is constructed so that the answer is known: it keeps every id the tiny
student's unrestricted greedy commentary uses on the parity inputs except sample 0's first token,
so the full head's unrestricted argmax falls outside the set at least at (sample 0, step 0).
"""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from rtvla_edge.core.errors import ExportError, InputError, VocabError, VocabTokenizerError
from rtvla_edge.exporters.decoder import lm_head
from rtvla_edge.runtime.kv_decoder import KVDecoder
from rtvla_edge.runtime.language import LanguageRunner, greedy
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.vocabulary import Vocabulary
from rtvla_edge.validate.compare import format_report
from rtvla_edge.validate.parity_runs import PARITY_TOKENS
from rtvla_edge.validate.vocab_contract import outside_steps
from tests.vocab.conftest import SAMPLES, required_ids

def test_the_decoder_keeps_only_the_kept_rows_stored_once(pruned, constructed, tiny_bundle):
    _, vocab, _ = constructed
    model = onnx.load(pruned.bundle / "decoder.onnx")
    head, weight = lm_head(model)
    dims = {init.name: tuple(init.dims) for init in model.graph.initializer}
    assert head.op_type == "Gemm" and dims[weight] == (len(vocab), 32)
    lookup = next(n for n in model.graph.node if n.op_type == "Gather" and "input_ids" in n.input)
    assert lookup.input[0] == weight  # tied: one (K, D) table serves the lookup and the head
    assert not any(d and d[0] == 151655 for d in dims.values())  # the full table left the graph
    full_head, full_weight = lm_head(onnx.load(tiny_bundle / "decoder.onnx"))
    assert full_head.op_type == "Gemm"
    full, small = (b / "decoder.onnx" for b in (tiny_bundle, pruned.bundle))
    assert full.stat().st_size - small.stat().st_size > (151655 - len(vocab)) * 32 * 4 * 0.99


def test_manifest_and_bundle_carry_the_vocabulary(pruned, constructed):
    _, vocab, _ = constructed
    manifest = pruned.manifest
    assert manifest["language"]["vocab"]["size"] == len(vocab)
    assert manifest["language"]["vocab"]["ids_sha256"] == vocab.sha256
    assert "vocab.json" in manifest["files"]
    assert manifest["graphs"]["decoder"]["outputs"][0]["shape"] == ["batch", 1, len(vocab)]


def test_parity_counts_the_unrestricted_argmax_outside_the_set(pruned, constructed, student, visual_tokens):
    _, vocab, left_out = constructed
    report = pruned.report
    assert report.passed
    assert report.checks["greedy tokens (onnxruntime vs torch, argmax over the kept ids)"].equal
    # Independently: the full head's logits at every step of the restricted trajectory, from one
    # full recomputation (no KV cache) of [latents; prompt; tokens].
    kept = torch.tensor(vocab.ids)
    restricted = student.explain(visual_tokens, PARITY_TOKENS, stop_ids=(), keep_ids=kept).tokens
    prompt = torch.tensor(student.cfg.language.prompt_ids).expand(SAMPLES, -1)
    with torch.no_grad():
        latents = student.resampler(visual_tokens)
        logits, _ = student.decoder(torch.cat([prompt, restricted[:, :-1]], 1), latents, last_only=False)
    first = latents.shape[1] + prompt.shape[1] - 1  # the position that predicts the first answer token
    argmax = logits[:, first:].argmax(-1)  # (B, steps)
    expected = int((~torch.isin(argmax, kept)).sum())
    found = report.vocab["unrestricted_argmax"]
    assert found["outside"] == expected >= 1 and found["steps"] == SAMPLES * PARITY_TOKENS
    assert found["first"][0] == {"sample": 0, "step": 0, "id": left_out}
    assert report.summary()["vocab"]["outside"] == expected


def test_runner_returns_real_ids_equal_to_the_full_bundle_restricted(pruned, tiny_bundle, constructed, visual_tokens):
    """Pruned head == full head restricted to the kept ids, token for token, both in onnxruntime."""
    _, vocab, _ = constructed
    kept = np.asarray(vocab.ids)
    pruned_runner = LanguageRunner(open_bundle(pruned.bundle))
    commentary = pruned_runner.generate(visual_tokens.numpy(), PARITY_TOKENS, stop_ids=(), return_logits=True)
    assert set(commentary.tokens.flatten()) <= set(vocab.ids)
    assert np.array_equal(commentary.vocab_ids, kept) and commentary.step_logits.shape[-1] == len(kept)

    full = LanguageRunner(open_bundle(tiny_bundle))
    kv: KVDecoder = full.kv
    latents = full.latents(visual_tokens.numpy())
    cache = kv.empty_cache(SAMPLES)

    def restricted_logits(last_positions):
        nonlocal cache
        if last_positions is None:
            outputs, cache = kv.step(full.prompt(SAMPLES), latents, cache)
        else:
            outputs, cache = kv.step(kept[last_positions][:, None], kv.no_embeds(SAMPLES), cache)
        return outputs["logits"][:, kept]

    expected = kept[greedy(restricted_logits, SAMPLES, PARITY_TOKENS, (), False).tokens]
    assert np.array_equal(commentary.tokens, expected)
    assert commentary.texts and all(isinstance(t, str) for t in commentary.texts)  # the tokenizer reads real ids


def test_a_vocabulary_covering_the_trajectory_changes_nothing(student, visual_tokens, unrestricted, tokenizer):
    ids = torch.tensor(sorted(set(unrestricted.flatten().tolist()) | required_ids(student.cfg, tokenizer)))
    generation = student.explain(visual_tokens, PARITY_TOKENS, stop_ids=(), keep_ids=ids, return_logits=True)
    assert torch.equal(generation.tokens, unrestricted)
    assert outside_steps(generation.step_logits.numpy(), ids.numpy())["outside"] == 0


def test_validate_reports_the_same_count(pruned, tiny_ckpt):
    from click.testing import CliRunner

    from rtvla_edge.cli import main

    result = CliRunner().invoke(main, ["validate", str(pruned.bundle), "--ckpt", str(tiny_ckpt), "--samples", "2", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["vocab"]["unrestricted_argmax"] == pruned.report.vocab["unrestricted_argmax"]
    outside = data["vocab"]["unrestricted_argmax"]
    assert (f"vocabulary ({data['vocab']['size']} ids): the full "
            f"head's unrestricted argmax fell outside it at {outside['outside']} of {outside['steps']} steps"
            in format_report(pruned.report))


def test_runner_refuses_stop_ids_outside_the_vocabulary(pruned, visual_tokens):
    runner = LanguageRunner(open_bundle(pruned.bundle))
    with pytest.raises(InputError) as info:
        runner.generate(visual_tokens.numpy(), 2, stop_ids=(151645, 99999))
    assert str(info.value) == f"stop_ids: ids [99999] are outside vocabulary {pruned.bundle / 'vocab.json'} ({len(runner.vocab)} ids)"


# --- bad input at export: refused before any graph is written ------------------------------------------
def _export(ckpt, out, vocab, tokenizer):
    from rtvla_edge.exporters.bundle import export_bundle

    return export_bundle(ckpt, out, tokenizer=tokenizer, vocab=vocab, samples=1)


def test_export_refuses_a_vocabulary_lacking_a_stop_id(tiny_ckpt, constructed, tokenizer_path, tmp_path):
    _, vocab, _ = constructed
    path = Vocabulary(tuple(i for i in vocab.ids if i != 151643), vocab.tokenizer_sha256, vocab.tokenizer_size).save(
        tmp_path / "v.json")
    with pytest.raises(VocabError) as info:
        _export(tiny_ckpt, tmp_path / "out", path, tokenizer_path)
    assert str(info.value) == (f"vocabulary {path}: lacks stop ids [151643]; the decoder must emit its stop ids and "
                               f"read its prompt (rebuild it with --profile for this model, or --add-ids)")
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))


@pytest.mark.parametrize("extra, what", [(151660, "model's decoder"), (151700, "tokenizer")])
def test_export_refuses_ids_beyond_the_model_or_tokenizer(tiny_ckpt, constructed, tokenizer_path, tmp_path, extra, what):
    _, vocab, _ = constructed
    path = Vocabulary(vocab.ids + (extra,), vocab.tokenizer_sha256, vocab.tokenizer_size).save(tmp_path / "v.json")
    with pytest.raises(VocabError) as info:
        _export(tiny_ckpt, tmp_path / "out", path, tokenizer_path)
    size = 151655 if what == "model's decoder" else 151669
    where = "model's decoder" if what == "model's decoder" else f"tokenizer {tokenizer_path}"
    assert str(info.value) == f"vocabulary {path}: ids [{extra}] lie beyond the {size} ids (0..{size - 1}) of the {where}"


def test_export_refuses_a_vocabulary_of_another_tokenizer(tiny_ckpt, constructed, other_tokenizer, tmp_path):
    path, vocab, _ = constructed
    with pytest.raises(VocabTokenizerError, match=rf"^vocabulary {path}: built with the tokenizer of sha256 "
                                                  rf"{vocab.tokenizer_sha256[:16]}, found \w{{16}} in {other_tokenizer}"):
        _export(tiny_ckpt, tmp_path / "out", path, other_tokenizer)


def test_export_needs_the_tokenizer_and_a_student(tiny_ckpt, constructed, tokenizer_path, tmp_path):
    from rtvla_edge.models.checkpoint import init_checkpoint

    path, vocab, _ = constructed
    with pytest.raises(VocabError) as info:
        _export(tiny_ckpt, tmp_path / "out", path, None)
    assert str(info.value) == (f"--vocab {path}: needs --tokenizer, the tokenizer it was built with (sha256 "
                               f"{vocab.tokenizer_sha256[:16]}), to check that its ids mean the same tokens")
    teacher = init_checkpoint("simlingo-tiny", tmp_path / "teacher.pt", seed=0).path
    with pytest.raises(ExportError, match="^--vocab prunes the student's decoder; a teacher bundle keeps its full vocabulary$"):
        _export(teacher, tmp_path / "out", path, tokenizer_path)
