"""Reusable seeded artefacts: a checkpoint and its bundle per (profile, seed, rtvla-edge version).

    $RTVLA_EDGE_CACHE/demo/<profile>-seed<seed>-v<version>/ckpt.pt
                                                          /bundle/

The same key always names the same random weights (seeded init), so a second run reuses them;
a new rtvla-edge version gets new artefacts, since export or init may have changed. Both files
are written atomically by `init_checkpoint` and `export_bundle`, so an interrupted run leaves
either a complete artefact or none, and a cached bundle is still hash-checked when it is opened.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from rtvla_edge import __version__
from rtvla_edge.core.paths import cache_root


@dataclass(frozen=True)
class Artefacts:
    checkpoint: Path
    bundle: Path
    built: tuple[str, ...]  # what this call had to make: "checkpoint", "bundle"
    seconds: dict[str, float]  # per step made, wall
    cpu_seconds: dict[str, float]  # per step made, this process's CPU time (all its threads)


def _current_bundle(bundle: Path) -> bool:
    """A cached bundle of this schema version (an older one is re-exported; its hashes are checked
    when it is opened, not here: hashing the true-size teacher takes seconds)."""
    from rtvla_edge.runtime.manifest import SCHEMA_VERSION, peek_manifest

    manifest = peek_manifest(bundle)
    return isinstance(manifest, dict) and manifest.get("schema_version") == SCHEMA_VERSION


def artefact_dir(profile: str, seed: int, root: Path | None = None) -> Path:
    return (root or cache_root() / "demo") / f"{profile}-seed{seed}-v{__version__}"


def cached_artefacts(profile: str, seed: int = 0, *, root: Path | None = None, samples: int = 1,
                     parity_tokens: int | None = None, tokenizer: str | Path | None = None,
                     progress=lambda message: None) -> Artefacts:
    """The checkpoint and bundle of `profile` at `seed`, made only when not cached yet."""
    from rtvla_edge.exporters.bundle import export_bundle
    from rtvla_edge.models.checkpoint import init_checkpoint

    directory = artefact_dir(profile, seed, root)
    directory.mkdir(parents=True, exist_ok=True)
    checkpoint, bundle = directory / "ckpt.pt", directory / "bundle"
    built, seconds, cpu_seconds = [], {}, {}
    if not checkpoint.is_file():
        progress(f"init {profile} (seed {seed}) -> {checkpoint}")
        start, cpu = time.perf_counter(), time.process_time()
        init_checkpoint(profile, checkpoint, seed=seed)
        built.append("checkpoint")
        seconds["init"], cpu_seconds["init"] = time.perf_counter() - start, time.process_time() - cpu
    if not _current_bundle(bundle):
        progress(f"export {profile} -> {bundle}")
        start, cpu = time.perf_counter(), time.process_time()
        extra = {} if parity_tokens is None else {"parity_tokens": parity_tokens}
        export_bundle(checkpoint, bundle, tokenizer=tokenizer, samples=samples, force=True, progress=progress, **extra)
        built.append("bundle")
        seconds["export"], cpu_seconds["export"] = time.perf_counter() - start, time.process_time() - cpu
    return Artefacts(checkpoint, bundle, tuple(built), seconds, cpu_seconds)
