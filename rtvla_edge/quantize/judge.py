"""The trained-decoder judge: SmolLM2-135M-Instruct (GGUF) through the same language recipe.

Placeholder until the GGUF import (issue 10) is merged: reports that the judge did not run.
"""

from __future__ import annotations


def trained_decoder_figures(precision: str, *, tokens: int, clear_margin: float, progress=lambda m: None):
    return {}, "trained-decoder judge (SmolLM2-135M) not run: GGUF import not available in this build"
