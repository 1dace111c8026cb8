"""`export --vocab`: the checks before any graph is written, and the vocabulary's manifest entry.

The bundle carries `vocab.json` (a copy of the vocabulary, hashed with every other file) and
`manifest.language.vocab`; the runner maps the decoder's output positions back to these ids
(`runtime.vocabulary.bundle_vocabulary`).
"""

from __future__ import annotations


from rtvla_edge.core.errors import VocabError
from rtvla_edge.runtime.tokenizer import load_tokenizer, tokenizer_from_json
from rtvla_edge.runtime.vocabulary import VOCAB_NAME, Vocabulary, load_vocabulary


def vocabulary_for_export(vocab_path, tokenizer_path, config, tokenizer_json: str | None = None) -> Vocabulary:
    """Load `vocab_path` and check it against the tokenizer it claims and the student it prunes:
    same tokenizer (hash), every id within the tokenizer and the decoder, prompt and stop ids kept.
    The tokenizer is `tokenizer_path`, else the checkpoint's own (`tokenizer_json`, as an import stores it)."""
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
