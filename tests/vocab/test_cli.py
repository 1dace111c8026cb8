"""`rtvla-edge vocab build|coverage`, and the --vocab options of export and distill at the command line."""

from __future__ import annotations

import json

from click.testing import CliRunner

from rtvla_edge.cli import EXIT_ERROR, EXIT_OK, EXIT_USAGE, main
from rtvla_edge.core.config import LanguageConfig
from rtvla_edge.runtime.vocabulary import load_vocabulary


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_build_from_text_records_groups_inputs_and_held_out_coverage(train_file, tokenizer_path, tmp_path):
    held_out = tmp_path / "held-out.txt"
    held_out.write_text("Turn left.\nTurn left at the zebra crossing.\n")
    out = tmp_path / "vocab.json"
    result = run("vocab", "build", "--from-text", train_file, "--tokenizer", tokenizer_path, "-o", out,
                 "--held-out", held_out, "--fill-to", 1000, "--json")
    assert result.exit_code == EXIT_OK, result.output
    data = json.loads(result.stdout)
    vocab = load_vocabulary(out)
    assert data["size"] == len(vocab) == 1000 and data["ids_sha256"] == vocab.sha256
    assert vocab.source["method"] == "text" and vocab.source["inputs"][0]["path"] == str(train_file)
    assert vocab.coverage["tokens"] == 11 and vocab.coverage["inside"] < 11  # " zebra crossing" is not in the text
    assert set(LanguageConfig().prompt_ids) <= set(vocab.ids)
    text = run("vocab", "coverage", out, held_out, "--tokenizer", tokenizer_path)
    assert text.exit_code == EXIT_OK and f"{vocab.coverage['inside']} of 11 tokens inside" in text.stdout


def test_build_from_a_distillation_data_folder_keeps_its_commentary_targets(tokenizer_path, tmp_path):
    from rtvla_edge.distill.data import DataFolder

    data_dir = tmp_path / "data"
    assert run("distill-data", "--synthetic", 4, "-o", data_dir, "--student-profile", "rtvla-tiny",
               "--teacher-profile", "simlingo-tiny").exit_code == EXIT_OK
    out = tmp_path / "vocab.json"
    result = run("vocab", "build", "--from-data", data_dir, "--tokenizer", tokenizer_path, "-o", out, "--no-bytes")
    assert result.exit_code == EXIT_OK, result.output
    targets = {int(t) for ids in DataFolder(data_dir).commentary_ids() for t in ids}
    vocab = load_vocabulary(out)
    assert targets <= set(vocab.ids) and vocab.source["method"] == "distill-data" and 0 not in vocab.ids


def test_usage_errors_exit_2(train_file, tokenizer_path, tmp_path):
    out = tmp_path / "v.json"
    neither = run("vocab", "build", "--tokenizer", tokenizer_path, "-o", out)
    assert neither.exit_code == EXIT_USAGE and "give either --from-text FILES... or --from-data DIR" in neither.output
    no_files = run("vocab", "build", "--from-text", "--tokenizer", tokenizer_path, "-o", out)
    assert no_files.exit_code == EXIT_USAGE and "--from-text needs at least one text file" in no_files.output
    bad_ids = run("vocab", "build", "--from-text", train_file, "--tokenizer", tokenizer_path, "-o", out, "--add-ids", "1,x")
    assert bad_ids.exit_code == EXIT_USAGE and "expected comma-separated token ids, found '1,x'" in bad_ids.output


def test_a_vocabulary_of_another_tokenizer_is_one_clean_error(train_file, tokenizer_path, other_tokenizer, tmp_path):
    out = tmp_path / "v.json"
    assert run("vocab", "build", "--from-text", train_file, "--tokenizer", tokenizer_path, "-o", out).exit_code == EXIT_OK
    result = run("vocab", "coverage", out, train_file, "--tokenizer", other_tokenizer)
    assert result.exit_code == EXIT_ERROR
    assert result.output.startswith(f"error: vocabulary {out}: built with the tokenizer of sha256 ")
    assert result.output.count("\n") == 1


def test_export_and_distill_take_vocab(train_file, tokenizer_path, tiny_ckpt, tmp_path):
    out = tmp_path / "v.json"
    assert run("vocab", "build", "--from-text", train_file, "--tokenizer", tokenizer_path, "-o", out).exit_code == EXIT_OK
    result = run("export", tiny_ckpt, "-o", tmp_path / "bundle", "--vocab", out)
    assert result.exit_code == EXIT_ERROR and f"error: --vocab {out}: needs --tokenizer" in result.output
    assert not (tmp_path / "bundle").exists()
    assert "--vocab" in run("distill", "--help").output
