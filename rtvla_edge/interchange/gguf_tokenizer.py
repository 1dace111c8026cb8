"""A GGUF file's tokenizer (`tokenizer.ggml.*` metadata) as a Hugging Face `tokenizer.json`.

Byte-level BPE (`tokenizer.ggml.model = "gpt2"`) only: the vocabulary and merges are copied as they
are; what GGUF names by one word, the pre-tokenizer, is rebuilt from llama.cpp's definition of that
word (`llama-vocab.cpp`, the regexes per `tokenizer.ggml.pre`). A pre-tokenizer this table does not
know is refused rather than guessed: a wrong split gives wrong ids with no error anywhere.
"""

from __future__ import annotations

import json
from pathlib import Path

from rtvla_edge.core.errors import SourceFormatError
from rtvla_edge.core.schema import Int, List, Object, String, check

_BYTE_LEVEL = {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": True, "use_regex": True}
_QWEN2_SPLIT = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"
                r"|\s*[\r\n]+|\s+(?!\S)|\s+")
# tokenizer.ggml.pre -> the equivalent `tokenizers` pre-tokenizer.
PRE_TOKENIZERS = {
    # GPT-2's regex, which the byte-level pre-tokenizer applies itself (use_regex).
    "default": _BYTE_LEVEL,
    "gpt2": _BYTE_LEVEL,
    # llama.cpp: {"\p{N}", GPT-2's regex}: every digit its own piece, then GPT-2's split.
    "smollm": {"type": "Sequence", "pretokenizers": [{"type": "Digits", "individual_digits": True}, _BYTE_LEVEL]},
    "starcoder": {"type": "Sequence", "pretokenizers": [{"type": "Digits", "individual_digits": True}, _BYTE_LEVEL]},
    "qwen2": {"type": "Sequence", "pretokenizers": [
        {"type": "Split", "pattern": {"Regex": _QWEN2_SPLIT}, "behavior": "Isolated", "invert": False},
        {**_BYTE_LEVEL, "use_regex": False}]},
}
_CONTROL, _USER_DEFINED = 3, 4  # llama.cpp token types that are matched whole, before the BPE
# The metadata a tokenizer is rebuilt from, in types (a mutated file may store any type under a key).
TOKENIZER = Object({"tokenizer.ggml.model": String(),
                    "tokenizer.ggml.tokens": List(String(allow_empty=True), min_length=1)},
                   {"tokenizer.ggml.pre": String(), "tokenizer.ggml.merges": List(String(allow_empty=True)),
                    "tokenizer.ggml.token_type": List(Int())})


def tokenizer_from_gguf(path: Path, reader) -> str | None:
    """The tokenizer.json text, or None when the file carries no tokenizer."""
    if "tokenizer.ggml.model" not in reader.fields:
        return None
    fields = {key: reader.fields[key].contents() for key in (*TOKENIZER.required, *TOKENIZER.optional)
              if key in reader.fields}
    check(fields, TOKENIZER, label=f"GGUF {path} metadata", error=SourceFormatError)
    model = fields["tokenizer.ggml.model"]
    if model != "gpt2":
        raise SourceFormatError(f"GGUF {path}: tokenizer.ggml.model is {model!r}; import rebuilds byte-level BPE "
                                f"('gpt2') tokenizers only")
    pre = fields.get("tokenizer.ggml.pre", "default")
    if pre not in PRE_TOKENIZERS:
        raise SourceFormatError(f"GGUF {path}: tokenizer.ggml.pre is {pre!r}, a pre-tokenizer import does not "
                                f"know; known: {sorted(PRE_TOKENIZERS)}")
    tokens = fields["tokenizer.ggml.tokens"]
    merges = fields.get("tokenizer.ggml.merges", [])
    types = fields.get("tokenizer.ggml.token_type", [1] * len(tokens))
    if len(types) != len(tokens):
        raise SourceFormatError(f"GGUF {path}: tokenizer.ggml.token_type holds {len(types):,} types for "
                                f"{len(tokens):,} tokens; expected one per token")
    added = [{"id": i, "content": token, "single_word": False, "lstrip": False, "rstrip": False,
              "normalized": False, "special": kind == _CONTROL}
             for i, (token, kind) in enumerate(zip(tokens, types)) if kind in (_CONTROL, _USER_DEFINED)]
    tokenizer = {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": added,
        "normalizer": {"type": "NFC"} if pre == "qwen2" else None,
        "pre_tokenizer": PRE_TOKENIZERS[pre],
        "post_processor": {"type": "ByteLevel", "add_prefix_space": True, "trim_offsets": False, "use_regex": True},
        "decoder": {"type": "ByteLevel", "add_prefix_space": True, "trim_offsets": True, "use_regex": True},
        "model": {"type": "BPE", "dropout": None, "unk_token": None, "continuing_subword_prefix": None,
                  "end_of_word_suffix": None, "fuse_unk": False, "byte_fallback": False, "ignore_merges": False,
                  "vocab": {token: i for i, token in enumerate(tokens)}, "merges": list(merges)},
    }
    return json.dumps(tokenizer, ensure_ascii=False)
