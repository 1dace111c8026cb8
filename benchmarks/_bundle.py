"""The benchmarks' default-student bundle, made once and cached.

    $RTVLA_BENCH_DIR (default ~/.cache/rtvla-edge/bench)/
        rtvla-small.pt     `rtvla-edge init --profile rtvla-small --seed 0`
        rtvla-small/       `rtvla-edge export rtvla-small.pt`, verified on every use

Making it needs the export extra (torch); using a cached one needs only the runtime.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

DEFAULT_PROFILE = "rtvla-small"


def progress(message: str) -> None:
    print(message, file=sys.stderr)


def bench_dir() -> Path:
    return Path(os.environ.get("RTVLA_BENCH_DIR", Path.home() / ".cache" / "rtvla-edge" / "bench"))


def default_bundle(profile: str = DEFAULT_PROFILE, *, rebuild: bool = False) -> Path:
    """A verified bundle of `profile` at seed 0, exported on first use (about a minute for rtvla-small)."""
    from rtvla_edge.core.errors import BundleError
    from rtvla_edge.runtime.manifest import open_bundle

    directory = bench_dir()
    bundle = directory / profile
    if bundle.is_dir() and not rebuild:
        try:
            open_bundle(bundle)
            return bundle
        except BundleError as exc:  # a stale or broken cache is rebuilt, and said so
            progress(f"cached bundle {bundle} is unusable ({exc}); re-exporting")
    from rtvla_edge.exporters.bundle import export_bundle
    from rtvla_edge.models.checkpoint import init_checkpoint

    directory.mkdir(parents=True, exist_ok=True)
    checkpoint = directory / f"{profile}.pt"
    progress(f"init {checkpoint} ({profile}, seed 0)")
    init_checkpoint(profile, checkpoint, seed=0, force=True)
    export_bundle(checkpoint, bundle, samples=1, force=True, progress=progress)
    return bundle
