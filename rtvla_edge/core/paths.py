"""Where rtvla-edge keeps what it reuses, and how a file is named by its content.

    cache_root()      $RTVLA_EDGE_CACHE, else ~/.cache/rtvla-edge: demo artefacts, judge graphs
    sha256_file(p)    the hex sha256 of a file's bytes, read in 1 MiB chunks (bundles of GBs)
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

CACHE_ENV = "RTVLA_EDGE_CACHE"


def cache_root() -> Path:
    """Where rtvla-edge keeps reusable artefacts: $RTVLA_EDGE_CACHE, else ~/.cache/rtvla-edge."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "rtvla-edge").expanduser()


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()
