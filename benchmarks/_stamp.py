"""The machine and version stamp every benchmark record carries (house style: versions, provider,
device, precision and threads travel with the numbers, so two records can be told apart).

    from _stamp import stamp, format_stamp
    record = {"stamp": stamp(threads=2, providers=runner.status.in_use), "results": ...}
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path


def cpu_model() -> str:
    """The CPU's marketing name (Linux /proc/cpuinfo, else what `platform` knows)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cores() -> tuple[int | None, int | None]:
    """(physical, logical) cores; physical is None without psutil."""
    try:
        import psutil

        return psutil.cpu_count(logical=False), psutil.cpu_count(logical=True)
    except ModuleNotFoundError:
        return None, os.cpu_count()


def stamp(*, threads: int | None, providers: tuple[str, ...] | list[str], precision: str = "fp32", **extra) -> dict:
    import cv2
    import numpy
    import onnxruntime

    physical, logical = cores()
    return {
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cpu": cpu_model(),
        "cores_physical": physical,
        "cores_logical": logical,
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "threads": threads,
        "providers": list(providers),
        "precision": precision,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "onnxruntime": onnxruntime.__version__,
        "numpy": numpy.__version__,
        "opencv": cv2.__version__,
        **extra,
    }


def format_stamp(record: dict) -> str:
    """Two lines for people: the machine, then the software."""
    s = record
    return (f"{s['cpu']}, {s['cores_physical']} physical / {s['cores_logical']} logical cores, "
            f"{s['threads']} threads, load {s['load_average_1m']:.2f}, {'+'.join(s['providers'])}, {s['precision']}\n"
            f"onnxruntime {s['onnxruntime']}, numpy {s['numpy']}, opencv {s['opencv']}, "
            f"python {s['python']}, {s['platform']}, {s['time']}")


def keep(text: str, name: str) -> Path:
    """Print a benchmark's record and keep it as benchmarks/results/<name>.txt (the README quotes these)."""
    print(text, end="")
    path = Path(__file__).parent / "results" / f"{name}.txt"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    return path


if __name__ == "__main__":
    print(format_stamp(stamp(threads=None, providers=["CPUExecutionProvider"])), file=sys.stdout)
