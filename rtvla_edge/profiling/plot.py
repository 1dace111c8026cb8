"""Latency distributions per mode, one PNG (matplotlib's Agg backend: no display needed).

One horizontal box per mode over its raw latencies, every sample drawn on top, on a log axis:
the modes span milliseconds (the student's frame) to tens of seconds (SimLingo as shipped).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtvla_edge.core.errors import RtvlaError

LABELS = {
    "student_vision": "student vision-only",
    "student_vision_language": "student vision+language",
    "student_eager": "student driving, PyTorch eager",
    "teacher_vision": "teacher vision-only",
    "teacher_kv": "teacher V+L, KV-cached",
    "teacher_shipped": "teacher V+L, as shipped",
}


def plot_latencies(report: dict, path: str | Path) -> Path:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ModuleNotFoundError:
        raise RtvlaError("--plot needs matplotlib (pip install 'rtvla-edge[export]')") from None
    path = Path(path)
    modes = [(LABELS.get(name, name), np.asarray(mode["samples_ms"])) for name, mode in report["modes"].items()]
    fig, ax = plt.subplots(figsize=(9, 1.0 + 0.6 * len(modes)))
    positions = np.arange(len(modes))
    ax.boxplot([samples for _, samples in modes], positions=positions, orientation="horizontal", widths=0.5, whis=(1, 99),
               showfliers=False)
    jitter = np.random.default_rng(0)
    for y, (_, samples) in zip(positions, modes):
        ax.scatter(samples, y + jitter.uniform(-0.15, 0.15, samples.size), s=8, alpha=0.6, color=f"C{y % 10}")
    ax.set_yticks(positions, [f"{label} (n={samples.size})" for label, samples in modes])
    ax.set_xscale("log")
    ax.set_xlabel("latency per call, ms (log scale); whiskers p1-p99")
    s = report["settings"]
    ax.set_title(f"rtvla-edge profile: {s['provider']}, {s['threads']} threads, {s['tokens']} tokens")
    ax.grid(axis="x", which="both", alpha=0.3)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise RtvlaError(f"--plot {path}: cannot write it ({exc.strerror})") from None
    finally:
        plt.close(fig)
    return path
