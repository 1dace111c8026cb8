"""The vocabulary file, its build from text and data folders, coverage, and the contract checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtvla_edge.core.config import LanguageConfig
from rtvla_edge.core.errors import VocabError, VocabTokenizerError
from rtvla_edge.runtime.vocabulary import Vocabulary, load_vocabulary
from rtvla_edge.validate.vocab_contract import outside_steps
from rtvla_edge.vocab.build import build_vocabulary, coverage, read_lines
from tests.vocab.conftest import TRAIN_TEXT

LANGUAGE = LanguageConfig()
MODEL_VOCAB = 151655


def build(tokenizer, lines=TRAIN_TEXT.splitlines(), **kwargs):
    options = dict(prompt_ids=LANGUAGE.prompt_ids, stop_ids=LANGUAGE.stop_ids, model_vocab_size=MODEL_VOCAB)
    return build_vocabulary(tokenizer.encode_lines(list(lines)), tokenizer, **{**options, **kwargs})


def test_build_keeps_every_required_group_and_the_text(tokenizer):
    vocab = build(tokenizer, add_ids=(42,))
    kept = set(vocab.ids)
    text_ids = {i for line in tokenizer.encode_lines(TRAIN_TEXT.splitlines()) for i in line}
    assert text_ids <= kept
    assert set(LANGUAGE.prompt_ids) | set(LANGUAGE.stop_ids) | {42} <= kept
    # The tokenizer's special ids that exist in the model (151,655 rows): 151643..151654, not 151655/151656.
    assert vocab.kept["special"] == list(range(151643, 151655))
    assert set(range(256)) <= kept and vocab.kept["bytes"] == 256  # Qwen2's byte-level alphabet is ids 0..255
    assert len(vocab) == len(text_ids | set(LANGUAGE.prompt_ids) | set(range(151643, 151655)) | set(range(256)) | {42})
    assert vocab.tokenizer_sha256 == tokenizer.sha256 and vocab.tokenizer_size == 151669


def test_min_count_drops_rare_ids_and_no_bytes_drops_the_alphabet(tokenizer):
    lines = ["Turn left.", "Turn left.", "Turn right."]
    vocab = build(tokenizer, lines, min_count=2, keep_bytes=False)
    left, right = tokenizer.encode_lines(["Turn left.", "Turn right."])
    assert set(left) <= set(vocab.ids) and right[1] not in vocab.ids  # " right" seen once
    assert 0 not in vocab.ids and vocab.kept["bytes"] == 0


def test_fill_to_reaches_exactly_n_with_printable_ascii_tokens(tokenizer):
    vocab = build(tokenizer, fill_to=2000)
    assert len(vocab) == 2000
    base = build(tokenizer)
    filled = sorted(set(vocab.ids) - set(base.ids))
    assert len(filled) == vocab.kept["fill"] == 2000 - len(base)
    texts = [tokenizer.tokenizer.decode([i]) for i in filled]
    assert all(t.isascii() and t.isprintable() for t in texts)
    # The lowest ranks first: every printable-ASCII id below the last one filled is kept.
    below = [i for i in range(filled[-1]) if tokenizer.printable_ascii(i)]
    assert set(below) <= set(vocab.ids)


def test_coverage_counts_tokens_inside_and_names_the_commonest_outside(tokenizer):
    vocab = build(tokenizer, keep_bytes=False)
    held_out = tokenizer.encode_lines(["Turn left.", "Turn left at the zebra crossing."])
    inside = sum(t in set(vocab.ids) for s in held_out for t in s)
    cov = coverage(vocab, held_out, tokenizer)
    assert cov["tokens"] == sum(map(len, held_out)) and cov["inside"] == inside < cov["tokens"]
    assert cov["share"] == pytest.approx(inside / cov["tokens"])
    assert cov["sequences_fully_inside"] == 1
    assert {o["id"] for o in cov["commonest_outside"]} == {t for s in held_out for t in s} - set(vocab.ids)


def test_file_round_trip_keeps_ids_and_provenance(tokenizer, tmp_path):
    vocab = build(tokenizer, fill_to=400)
    path = vocab.save(tmp_path / "v.json")
    again = load_vocabulary(path)
    assert again.ids == vocab.ids and again.sha256 == vocab.sha256 and again.kept == vocab.kept
    with pytest.raises(VocabError) as info:
        vocab.save(path)
    assert str(info.value) == f"vocabulary {path}: exists (pass --force to replace it)"


def test_an_edited_file_is_refused_by_its_hash(tokenizer, tmp_path):
    path = build(tokenizer).save(tmp_path / "v.json")
    data = json.loads(path.read_text())
    data["ids"] = data["ids"][:-1]
    path.write_text(json.dumps(data))
    with pytest.raises(VocabError, match=r"ids_sha256 \w{16} does not match its ids \(\w{16}\): the file was edited"):
        load_vocabulary(path)


@pytest.mark.parametrize("content, message", [
    ("not json", "is not valid JSON"),
    ('{"format": "other", "format_version": 1}', ": expected format 'rtvla-edge/vocab' version 1, found "
                                                  "{'format': 'other', 'format_version': 1}"),
    ('{"format": "rtvla-edge/vocab", "format_version": 1, "ids": [1]}', " field 'ids_sha256' is missing"),
])
def test_malformed_files_are_typed_errors(tmp_path, content, message):
    path = tmp_path / "v.json"
    path.write_text(content)
    with pytest.raises(VocabError) as info:
        load_vocabulary(path)
    assert str(info.value).startswith(f"vocabulary {path}") and message in str(info.value)


def test_unsorted_or_duplicate_ids_are_refused():
    with pytest.raises(VocabError, match="ids must be a non-empty, sorted list of unique ints >= 0"):
        Vocabulary((3, 3), "h", 10)


def test_a_vocabulary_lacking_stop_and_prompt_ids_names_them():
    vocab = Vocabulary(tuple(sorted(set(LANGUAGE.prompt_ids) - {872})), "h", 151669, path="v.json")
    with pytest.raises(VocabError) as info:
        vocab.check_keeps(LANGUAGE.prompt_ids, LANGUAGE.stop_ids)
    assert str(info.value) == ("vocabulary v.json: lacks stop ids [151643] and prompt ids [872]; the decoder must "
                               "emit its stop ids and read its prompt (rebuild it with --profile for this model, "
                               "or --add-ids)")


def test_ids_beyond_the_tokenizer_and_another_tokenizer_are_refused(tokenizer):
    vocab = Vocabulary((5, 151669, 151700), tokenizer.sha256, 151669, path="v.json")
    with pytest.raises(VocabError) as info:
        vocab.check_tokenizer(tokenizer.sha256, tokenizer.size, "tok.json")
    assert str(info.value) == "vocabulary v.json: ids [151669, 151700] lie beyond the 151669 ids (0..151668) of the tokenizer tok.json"
    other = Vocabulary((5,), "0" * 64, 151669, path="v.json")
    with pytest.raises(VocabTokenizerError) as info:
        other.check_tokenizer(tokenizer.sha256, tokenizer.size, "tok.json")
    assert str(info.value) == (f"vocabulary v.json: built with the tokenizer of sha256 {'0' * 16}, found "
                               f"{tokenizer.sha256[:16]} in tok.json; rebuild the vocabulary with this tokenizer")


def test_build_refuses_ids_outside_the_model_and_tokenizer(tokenizer):
    with pytest.raises(VocabError) as info:
        build(tokenizer, add_ids=(151660,))
    assert str(info.value) == (f"--add-ids [151660]: outside the model ({MODEL_VOCAB} ids) and tokenizer "
                               f"{tokenizer.path} (151669 ids)")


def test_the_tokenizer_hash_is_the_id_table_not_the_file_bytes(tokenizer, tokenizer_path, tmp_path, other_tokenizer):
    from rtvla_edge.runtime.tokenizer import load_tokenizer

    reformatted = tmp_path / "same.json"
    reformatted.write_text(json.dumps(json.loads(tokenizer_path.read_text()), indent=1))
    assert load_tokenizer(reformatted).sha256 == tokenizer.sha256
    assert load_tokenizer(other_tokenizer).sha256 != tokenizer.sha256


def test_read_lines_skips_blank_lines_and_names_missing_files(tmp_path):
    (tmp_path / "a.txt").write_text("one\n\n  two  \n")
    assert read_lines([tmp_path / "a.txt"]) == ["one", "two"]
    with pytest.raises(VocabError) as info:
        read_lines([tmp_path / "missing.txt"])
    assert str(info.value) == f"text {tmp_path / 'missing.txt'}: expected a text file, found nothing"


def test_outside_steps_counts_the_unrestricted_argmax_outside_the_set():
    logits = np.zeros((2, 3, 6), np.float32)
    argmax = [[1, 4, 2], [5, 1, 0]]  # kept {0, 1, 2}: outside at (0, 1) and (1, 0)
    for b, row in enumerate(argmax):
        for t, token in enumerate(row):
            logits[b, t, token] = 1.0
    found = outside_steps(logits, [0, 1, 2])
    assert found == {"steps": 6, "outside": 2, "share": pytest.approx(2 / 6),
                     "first": [{"sample": 0, "step": 1, "id": 4}, {"sample": 1, "step": 0, "id": 5}]}


def test_export_checks_against_the_checkpoints_own_tokenizer(tokenizer, tokenizer_path, other_tokenizer, tmp_path):
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.exporters.vocabulary import vocabulary_for_export

    config = load_profile("rtvla-tiny").config
    path = build(tokenizer).save(tmp_path / "v.json")
    vocab = vocabulary_for_export(path, None, config, tokenizer_json=tokenizer_path.read_text())
    assert vocab.sha256 == load_vocabulary(path).sha256
    with pytest.raises(VocabTokenizerError, match=r"found \w{16} in the checkpoint's tokenizer; rebuild"):
        vocabulary_for_export(path, None, config, tokenizer_json=other_tokenizer.read_text())
