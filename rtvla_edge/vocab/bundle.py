"""A vocabulary in a bundle: the checks before export, the file it ships, its manifest entry.

The bundle carries `vocab.json` (a copy of the vocabulary, hashed with every other file) and
`manifest.language.vocab`; the runner maps the decoder's output positions back to these ids.
"""

from __future__ import annotations

from pathlib import Path

from rtvla_edge.errors import VocabError
from rtvla_edge.vocab.vocabulary import Vocabulary, load_vocabulary

VOCAB_NAME = "vocab.json"


def vocabulary_for_export(vocab_path, tokenizer_path, config, tokenizer_json: str | None = None) -> Vocabulary:
    """Load `vocab_path` and check it against the tokenizer it claims and the student it prunes:
    same tokenizer (hash), every id within the tokenizer and the decoder, prompt and stop ids kept.
    The tokenizer is `tokenizer_path`, else the checkpoint's own (`tokenizer_json`, as an import stores it)."""
    from rtvla_edge.vocab.build import load_tokenizer, tokenizer_from_json

    vocab = load_vocabulary(vocab_path)
    if tokenizer_path is not None:
        tokenizer = load_tokenizer(tokenizer_path)
    elif tokenizer_json is not None:
        tokenizer = tokenizer_from_json(tokenizer_json, "the checkpoint's tokenizer")
    else:
        raise VocabError(f"--vocab {vocab_path}: needs --tokenizer, the tokenizer it was built with "
                         f"(sha256 {vocab.tokenizer_sha256[:16]}), to check that its ids mean the same tokens")
    vocab.check_tokenizer(tokenizer.sha256, tokenizer.size, tokenizer.path)
    vocab.check_within(config.decoder.vocab_size, "model's decoder")
    vocab.check_keeps(config.language.prompt_ids, config.language.stop_ids)
    return vocab


def manifest_entry(vocab: Vocabulary) -> dict:
    return {"file": VOCAB_NAME, "size": len(vocab), "ids_sha256": vocab.sha256,
            "tokenizer_sha256": vocab.tokenizer_sha256,
            "input_ids": "positions in the vocabulary's ids", "logits": "over the vocabulary's ids, in order"}


def bundle_vocabulary(root: Path, language: dict) -> Vocabulary | None:
    """The vocabulary a verified bundle ships, or None for a full-vocabulary bundle."""
    entry = language.get("vocab")
    if entry is None:
        return None
    vocab = load_vocabulary(Path(root) / entry["file"])
    if vocab.sha256 != entry["ids_sha256"]:
        raise VocabError(f"vocabulary {vocab.where}: ids_sha256 {vocab.sha256[:16]} is not the manifest's "
                         f"{entry['ids_sha256'][:16]}")
    return vocab
