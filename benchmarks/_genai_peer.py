"""onnxruntime-genai int4 as a peer, on exactly our decoder's dims (rtvla-small by default).

    a seeded random Qwen2ForCausalLM with the decoder's dims (tied embeddings) -> save_pretrained
    -> onnxruntime-genai's model builder, `-p int4 -e cpu` (its CPU default: MatMulNBits int4,
       GroupQueryAttention, its own fused norms and rotary)
    -> timed with its Generator: append_tokens(prompt) (prefill), then generate_next_token per token

Random weights are fine for a speed peer: kernels do not look at values. Made once, cached under
the benchmarks' directory. Skipped, with the reason, where onnxruntime-genai or transformers is missing.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def unavailable_reason() -> str | None:
    try:
        import onnxruntime  # noqa: F401  (genai finds libonnxruntime through the loaded module)
        import onnxruntime_genai  # noqa: F401
        import transformers  # noqa: F401
    except Exception as exc:  # genai aborts or raises on a missing library; either way: not measured
        return f"onnxruntime-genai peer skipped: {type(exc).__name__}: {exc}"
    return None


def build(transformer: dict, vocab: int, directory: Path, progress=print) -> Path:
    """The genai int4 model folder for these dims (built once)."""
    out = directory / "genai-int4"
    if (out / "genai_config.json").is_file():
        return out
    import torch
    from transformers import Qwen2Config, Qwen2ForCausalLM

    hf = directory / "hf-random"
    config = Qwen2Config(hidden_size=transformer["hidden"], num_hidden_layers=transformer["layers"],
                         num_attention_heads=transformer["heads"], num_key_value_heads=transformer["kv_heads"],
                         intermediate_size=transformer["ffn"], vocab_size=vocab, tie_word_embeddings=True,
                         rope_theta=transformer["rope_theta"], rms_norm_eps=transformer["norm_eps"],
                         max_position_embeddings=4096, torch_dtype="float32")
    torch.manual_seed(0)
    Qwen2ForCausalLM(config).eval().save_pretrained(hf)
    import onnxruntime_genai

    builder = Path(onnxruntime_genai.__file__).parent / "models" / "builder.py"
    progress(f"genai peer: building int4 model with {builder.name}")
    with open(directory / "genai-build.log", "w") as log:  # the builder narrates every node
        subprocess.run([sys.executable, str(builder), "-i", str(hf), "-o", str(out), "-p", "int4", "-e", "cpu",
                        "-c", str(directory / "genai-cache")], check=True, stdout=log, stderr=log, cwd=builder.parent)
    return out


class GenaiPeer:
    """The built model, loaded once; `run()` times one greedy generation of prompt + new_tokens."""

    def __init__(self, model_dir: Path, prompt: np.ndarray, new_tokens: int, threads: int):
        import json

        import onnxruntime  # noqa: F401
        import onnxruntime_genai as og

        config_path = model_dir / "genai_config.json"
        config = json.loads(config_path.read_text())
        options = config["model"]["decoder"].setdefault("session_options", {})
        if options.get("intra_op_num_threads") != threads:  # the same thread count as ours
            options["intra_op_num_threads"] = threads
            config_path.write_text(json.dumps(config, indent=4))
        self.og, self.model = og, og.Model(str(model_dir))
        self.prompt, self.new_tokens = prompt.astype(np.int32), new_tokens

    def run(self) -> dict:
        params = self.og.GeneratorParams(self.model)
        params.set_search_options(max_length=len(self.prompt) + self.new_tokens, do_sample=False)
        generator = self.og.Generator(self.model, params)
        t0 = time.perf_counter()
        generator.append_tokens(self.prompt)  # the prefill: its logits give token 1
        t1 = time.perf_counter()
        steps = []
        for _ in range(self.new_tokens - 1):
            s0 = time.perf_counter()
            generator.generate_next_token()
            steps.append(time.perf_counter() - s0)
        total = time.perf_counter() - t0
        return {"prefill96_ms": (t1 - t0) * 1e3, "token64_ms": float(np.median(steps)) * 1e3, "total_ms": total * 1e3}
