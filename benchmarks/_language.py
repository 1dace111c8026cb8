"""The language benchmarks' common start: a bundle's LanguageRunner and seeded visual tokens.

    bundle, threads, runner, visual = open_language(args.bundle, args.threads)
"""

from __future__ import annotations

import numpy as np

from _bundle import default_bundle
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import Bundle, open_bundle
from rtvla_edge.runtime.session import SessionConfig, physical_cores


def open_language(bundle_dir: str | None, threads: int | None) -> tuple[Bundle, int, LanguageRunner, np.ndarray]:
    """The bundle (default: the cached rtvla-small), the thread count, its runner, V^S (1, N, D) seeded."""
    bundle = open_bundle(bundle_dir or default_bundle())
    threads = threads or physical_cores()
    runner = LanguageRunner(bundle, SessionConfig(threads=threads))
    visual = np.random.default_rng(0).standard_normal((1, *runner.visual_shape), np.float32)
    return bundle, threads, runner, visual
