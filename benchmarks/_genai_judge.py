"""onnxruntime-genai's int4 on the trained judges: a judge decoder (SmolLM2-135M as imported, or off
its grid) saved as a Hugging Face LlamaForCausalLM, built by genai's model builder at its CPU int4
default (`-p int4 -e cpu`), and measured as our recipes are: teacher-forced over the held-out text
against the same fp32 decoder in torch (`validate.gates.NextTokenFigures`).

genai's graph takes the whole text in one call (past length 0) and returns logits at every position,
so the figures need no decode loop. Needs onnxruntime-genai and transformers (the `peers` extra);
without them, or when the builder fails, `figures` says why instead.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np


def hf_folder(decoder, tokenizer_json: str, directory: Path) -> Path:
    """`decoder` (rtvla_edge.models.decoder.Decoder, tied embeddings) and its tokenizer as a
    LlamaForCausalLM folder (genai's builder reads the tokenizer too)."""
    import json

    from transformers import LlamaConfig, LlamaForCausalLM

    t = decoder.cfg.transformer
    config = LlamaConfig(hidden_size=t.hidden, num_hidden_layers=t.layers, num_attention_heads=t.heads,
                         num_key_value_heads=t.kv_heads, intermediate_size=t.ffn, vocab_size=decoder.cfg.vocab_size,
                         tie_word_embeddings=True, rope_theta=t.rope_theta, rms_norm_eps=t.norm_eps,
                         max_position_embeddings=4096, hidden_act="silu", attention_bias=False, mlp_bias=False)
    model = LlamaForCausalLM(config)
    state = {("model." + key.removeprefix("stack.")) if key.startswith("stack.") else "model." + key: value
             for key, value in decoder.state_dict().items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or missing not in ([], ["lm_head.weight"]):  # the tied head is the embedding
        raise RuntimeError(f"Llama layout mismatch: missing {missing}, unexpected {unexpected}")
    model.tie_weights()
    model.save_pretrained(directory)
    (directory / "tokenizer.json").write_text(tokenizer_json)
    (directory / "tokenizer_config.json").write_text(json.dumps({"tokenizer_class": "PreTrainedTokenizerFast"}))
    return directory


def build_int4(decoder, tokenizer_json: str, directory: Path) -> Path:
    import onnxruntime_genai

    out = directory / "genai-int4"
    directory.mkdir(parents=True, exist_ok=True)
    builder = Path(onnxruntime_genai.__file__).parent / "models" / "builder.py"
    with open(directory / "genai-build.log", "w") as log:  # the builder narrates every node
        subprocess.run([sys.executable, str(builder), "-i", str(hf_folder(decoder, tokenizer_json, directory / "hf")), "-o", str(out),
                        "-p", "int4", "-e", "cpu", "-c", str(directory / "cache")], check=True, stdout=log, stderr=log,
                       cwd=builder.parent)
    return out / "model.onnx"


def figures(decoder, tokenizer_json: str, ids: np.ndarray, directory: Path, threads: int = 2) -> dict:
    """The field's figures of genai's int4 graph of `decoder` over `ids`, or {"not measured": why}."""
    try:
        import onnxruntime as ort
        import torch

        from rtvla_edge.validate.gates import NextTokenFigures

        path = build_int4(decoder, tokenizer_json, directory)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        t = decoder.cfg.transformer
        feed = {"input_ids": ids[None].astype(np.int64), "attention_mask": np.ones((1, len(ids)), np.int64)}
        for graph_input in session.get_inputs():
            if graph_input.name.startswith("past_key_values."):
                feed[graph_input.name] = np.zeros((1, t.kv_heads, 0, t.hidden // t.heads), np.float32)
            elif graph_input.name == "position_ids":
                feed["position_ids"] = np.arange(len(ids), dtype=np.int64)[None]
        logits = session.run(["logits"], feed)[0][0]  # (T, V): every position
        with torch.no_grad():
            reference, _ = decoder(torch.from_numpy(ids)[None], last_only=False)
        stats = NextTokenFigures()
        stats.add(reference[0, :-1].numpy(), logits[:-1], ids[1:])
        return {**stats.figures(), "graph_mb": sum(p.stat().st_size for p in path.parent.glob("model.onnx*")) / 1e6}
    except Exception as exc:  # a peer that cannot be built or run is reported, never a crash of the benchmark
        return {"not measured": f"{type(exc).__name__}: {str(exc)[:200]}"}
