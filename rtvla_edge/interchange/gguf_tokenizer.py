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


def tokenizer_from_gguf(path: Path, reader) -> str | None:
    """The tokenizer.json text, or None when the file carries no tokenizer."""
    fields = reader.fields
    if "tokenizer.ggml.model" not in fields:
        return None
    model = fields["tokenizer.ggml.model"].contents()
    if model != "gpt2":
        raise SourceFormatError(f"GGUF {path}: tokenizer.ggml.model is {model!r}; import rebuilds byte-level BPE "
                                f"('gpt2') tokenizers only")
    pre = fields["tokenizer.ggml.pre"].contents() if "tokenizer.ggml.pre" in fields else "default"
    if pre not in PRE_TOKENIZERS:
        raise SourceFormatError(f"GGUF {path}: tokenizer.ggml.pre is {pre!r}, a pre-tokenizer import does not "
                                f"know; known: {sorted(PRE_TOKENIZERS)}")
    tokens = fields["tokenizer.ggml.tokens"].contents()
    merges = fields["tokenizer.ggml.merges"].contents() if "tokenizer.ggml.merges" in fields else []
    types = (fields["tokenizer.ggml.token_type"].contents() if "tokenizer.ggml.token_type" in fields
             else [1] * len(tokens))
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
