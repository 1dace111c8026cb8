"""The embedded runtime runs with torch and onnx unimportable, as on a vehicle image without them,
and loads nothing of rtvla_edge beyond `core` and `runtime` (what a vehicle image carries)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

from rtvla_edge.runtime import DrivingRunner, LanguageRunner

REPO = Path(__file__).resolve().parents[2]

# An import hook, installed before anything else is imported, that makes every module of these
# packages (and their submodules) fail to import, as if they were not installed.
SCRIPT = textwrap.dedent("""
    import importlib.abc, json, sys

    BLOCKED = {"torch", "onnx", "onnxscript", "timm", "torchvision"}

    class Blocker(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ModuleNotFoundError(f"No module named {name!r} (blocked by test_torch_free)")
            return None

    sys.meta_path.insert(0, Blocker())

    import numpy as np
    from rtvla_edge.runtime import DrivingRunner, LanguageRunner

    frame = np.random.default_rng(0).integers(0, 256, (512, 1024, 4), dtype=np.uint8)
    runner = DrivingRunner(sys.argv[1], threads=1, warmup=1)
    plan = runner.step(frame, 5.0, [[10.0, 0.0], [20.0, 1.0]], keep_visual_tokens=True)
    language = LanguageRunner(runner.bundle, runner.session_config)
    commentary = language.generate(plan.visual_tokens[None], 6, stop_ids=())
    print(json.dumps({
        "path": plan.path.tolist(), "tokens": commentary.tokens.tolist(),
        "loaded": sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED),
        "outside_runtime": sorted(m for m in sys.modules if m.startswith("rtvla_edge.")
                                  and m.split(".")[1] not in ("core", "runtime")),
    }))
""")


def test_runtime_runs_without_torch_or_onnx(tiny_bundle):
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(tiny_bundle)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["loaded"] == []
    assert result["outside_runtime"] == []

    # The same frame in this process (where torch is importable) gives the same plan and tokens.
    frame = np.random.default_rng(0).integers(0, 256, (512, 1024, 4), dtype=np.uint8)
    runner = DrivingRunner(tiny_bundle, threads=1, warmup=1)
    plan = runner.step(frame, 5.0, [[10.0, 0.0], [20.0, 1.0]], keep_visual_tokens=True)
    np.testing.assert_array_equal(np.asarray(result["path"], np.float32), plan.path)
    commentary = LanguageRunner(runner.bundle, runner.session_config).generate(plan.visual_tokens[None], 6, stop_ids=())
    assert result["tokens"] == commentary.tokens.tolist()
