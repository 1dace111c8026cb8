"""Weights interchange: published weights (GGUF, Hugging Face, timm, InternVL2, SimLingo) in, an
rtvla-edge checkpoint out, every tensor accounted for (design.md section 9)."""

from rtvla_edge.interchange.importer import PARTS, ImportResult, import_weights

__all__ = ["PARTS", "ImportResult", "import_weights"]
