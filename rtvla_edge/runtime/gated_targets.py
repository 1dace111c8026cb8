"""Which execution targets a bundle was gated on, and why a graph may not run on OpenVINO.

A bundle's own proof (fp32 parity, or the gates of its precision) was measured on onnxruntime's CPU
kernels. Another backend computes the same graph its own way (OpenVINO fuses, reorders and, at its
bf16 hint, rounds differently), so that proof does not carry over: a bundle runs on OpenVINO only at
an inference precision it was gated at there. `rtvla-edge quantize --target openvino|openvino-bf16`
runs the gates on that target and records the verdict in the manifest:

    manifest["gated_on"] = {"openvino/bf16": {"target": "openvino-bf16", "target_source": "builtin",
                                              "report": "gates-openvino-bf16.json"}}

keyed by `execution_key`: the backend and the inference precision hint asked for (the precision the
compiled model took is in every SessionStatus). The entry is part of the manifest's digest (the
runtime acts on it, runtime/binding.py): it is written before the target's gates run and stands
because a failed gate leaves no bundle; their figures are in the report it names, a hashed file. A
bundle without the key was gated on onnxruntime only.
"""

from __future__ import annotations

GATED_ON = "gated_on"
OPENVINO_KEY = "openvino/{hint}"
# What exporters.passes.fuse_patch_rope records since it spells out per-token position ids. A graph
# fused before then feeds RotaryEmbedding onnxruntime's (1,) start offset, which OpenVINO's ONNX
# frontend (2026.4) misreads: q and k rotate wrongly, with no error (see exporters/passes.py).
ROTARY_POSITION_IDS = "per token"


def execution_key(hint: str) -> str:
    """The gated_on key of OpenVINO at INFERENCE_PRECISION_HINT `hint`."""
    return OPENVINO_KEY.format(hint=hint)


def gated_keys(manifest: dict) -> list[str]:
    """The execution keys whose gates this bundle passed (recorded by quantize --target)."""
    return sorted(manifest.get(GATED_ON) or {})


def openvino_refusal(name: str, graph, entry: dict, manifest: dict, hint: str, *, gating: bool = False) -> str | None:
    """Why graph `name` (its GraphInfo and manifest entry) of a bundle (its manifest) may not run on
    OpenVINO at `hint`, or None. gating: the graph is opened to be judged there (the gates write the
    record this checks, so they cannot need it); what OpenVINO cannot run right is refused even then."""
    if any(t.name.startswith("past_key_values.") for t in graph.inputs):
        return (f"graph {name!r} takes a KV cache, and the KV decoder steps it through onnxruntime's IO binding "
                f"and OrtValues (runtime/kv_decoder.py), which the OpenVINO backend does not offer")
    if fused_rope_with_offset(entry):
        return (f"graph {name!r} fuses its patch RoPE with onnxruntime's (1,) position offset, which OpenVINO's ONNX "
                f"frontend misreads (q and k rotate wrongly, without an error); export or derive it again with this "
                f"version, whose RotaryEmbedding takes per-token position ids")
    key = execution_key(hint)
    if gating or key in gated_keys(manifest):
        return None
    return (f"graph {name!r} ({entry.get('precision', 'fp32')}) was never gated on OpenVINO at {hint} (the manifest's "
            f"{GATED_ON} has {gated_keys(manifest)}; its own proof was measured on onnxruntime's kernels); derive it "
            f"for that target from its fp32 bundle: rtvla-edge quantize FP32_BUNDLE -o OUT --ckpt CKPT --precision "
            f"{manifest.get('precision', 'fp32')} --target {'openvino' if hint == 'f32' else 'openvino-' + hint}")


def fused_rope_with_offset(entry: dict) -> bool:
    """The graph's patch RoPE was fused (by export --fuse-rope, or by the int8 recipe's preparation)
    before the pass spelled out per-token position ids."""
    passes = [p for p in entry.get("graph_passes", []) if p.get("pass") == "fuse_patch_rope" and p.get("rewrites")]
    prepared = (entry.get("recipe") or {}).get("prepared_with") or {}
    records = passes + ([prepared] if prepared.get("patch_rope_fused") else [])
    return any(record.get("rotary_position_ids") != ROTARY_POSITION_IDS for record in records)
