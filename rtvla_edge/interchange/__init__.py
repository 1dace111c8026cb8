"""Weights interchange: published weights (GGUF, Hugging Face, timm, InternVL2, SimLingo) in, an
rtvla-edge checkpoint out, every tensor accounted for (design.md section 9)."""

from rtvla_edge.interchange.importer import PARTS, ImportResult, import_weights
from rtvla_edge.interchange.provenance import provenance_lines

__all__ = ["PARTS", "ImportResult", "import_weights", "provenance_lines"]
