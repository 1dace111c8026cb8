"""The PyTorch eager baseline: the same student's driving branch, run by torch on the same threads.

It is fed exactly what onnxruntime's driving graph is fed (the Preprocessor's uint8 RGB image,
speed, target points) and timed like the graph run alone (`Plan.inference_ms`), so the two
numbers differ by runtime only. torch is optional: without it the report says so.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from rtvla_edge.core.paths import sha256_file
from rtvla_edge.profiling.modes import Scene
from rtvla_edge.runtime.manifest import Bundle
from rtvla_edge.runtime.preprocess import Preprocessor


def unavailable_reason(checkpoint: str | Path | None) -> str | None:
    """Why there can be no eager baseline, or None when there can."""
    if checkpoint is None:
        return "no --ckpt given: the eager baseline needs the student's checkpoint"
    if importlib.util.find_spec("torch") is None:
        return "torch is not installed (pip install 'rtvla-edge[export]'): no PyTorch eager baseline"
    return None


class EagerDriving:
    def __init__(self, checkpoint: str | Path, bundle: Bundle, scene: Scene, threads: int):
        import torch

        from rtvla_edge.models.checkpoint import load_checkpoint

        torch.set_num_threads(threads)
        self.threads = threads
        self.model = load_checkpoint(checkpoint).model.eval()
        self.matches_bundle = sha256_file(Path(checkpoint)) == bundle.manifest["model"]["checkpoint"]["sha256"]
        image = Preprocessor(bundle.config["preprocess"])(scene.frame)
        self.inputs = (torch.from_numpy(image.copy()), torch.tensor([[scene.speed]], dtype=torch.float32),
                       torch.from_numpy(scene.target_points[None].astype("float32")))
        self._inference_mode = torch.inference_mode

    def run(self):
        def call():
            with self._inference_mode():
                self.model(*self.inputs)

        return call
