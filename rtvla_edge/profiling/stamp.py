"""The stamp every benchmark record carries: machine, versions, providers, precision, bundle identity.

Also how busy the machine was with other work while we measured: on a shared machine a second job
halves a 2-core CPU, and a latency measured then is not this model's latency. `CpuContention`
reads /proc/stat (all CPUs) and our own CPU time around the run; what the machine spent beyond our
process is someone else's.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import shutil
import subprocess
import time
from pathlib import Path

from rtvla_edge import __version__
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.runtime.manifest import MANIFEST_NAME, Bundle

PACKAGES = ("onnxruntime", "openvino", "onnx", "torch", "numpy", "opencv-python-headless")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def gpus() -> list[str]:
    """`nvidia-smi`'s view of the GPUs; empty when it is absent (no NVIDIA driver on this machine)."""
    if shutil.which("nvidia-smi") is None:
        return []
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20, check=True).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        return [f"nvidia-smi failed: {exc}"]
    return [line.strip() for line in out.splitlines() if line.strip()]


def versions() -> dict[str, str | None]:
    """Installed versions read from package metadata: nothing is imported (torch takes seconds)."""
    found = {"rtvla-edge": __version__}
    for name in PACKAGES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = None
    return found


def machine(threads: int) -> dict:
    import onnxruntime as ort

    from rtvla_edge.runtime.session import physical_cores

    return {
        "cpu": cpu_model(),
        "physical_cores": physical_cores(),
        "logical_cpus": os.cpu_count(),
        "threads": threads,
        "gpus": gpus() or ["none: no nvidia-smi on this machine"],
        "onnxruntime_providers_available": ort.get_available_providers(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions(),
    }


def bundle_identity(bundle: Bundle) -> dict:
    """What a bundle is: the manifest's sha256 covers every file's sha256, so it names the whole bundle."""
    model = bundle.manifest["model"]
    return {"path": str(bundle.root), "manifest_sha256": sha256_file(bundle.root / MANIFEST_NAME),
            "profile": model.get("profile"), "kind": model.get("kind"), "precision": bundle.manifest.get("precision")}


class CpuContention:
    """Share of the machine's CPU time used by other processes between `start()` and `stop()`."""

    def __init__(self):
        self._ticks_per_s = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        self._start = None

    @staticmethod
    def _machine_ticks() -> tuple[int, int] | None:
        """(busy, total) ticks over all CPUs; None off Linux."""
        try:
            fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
        except (OSError, ValueError):
            return None
        idle = fields[3] + fields[4]  # idle + iowait
        return sum(fields) - idle, sum(fields)

    def _own_seconds(self) -> float:
        t = os.times()
        return t.user + t.system + t.children_user + t.children_system

    def start(self) -> "CpuContention":
        self._start = (self._machine_ticks(), self._own_seconds(), os.getloadavg(), time.time())
        return self

    def stop(self) -> dict:
        ticks, own, load, now = self._machine_ticks(), self._own_seconds(), os.getloadavg(), time.time()
        start_ticks, start_own, start_load, start_time = self._start
        result = {"load_average_start": list(start_load), "load_average_end": list(load),
                  "seconds": round(now - start_time, 2), "others_cpu_share": None}
        if ticks and start_ticks and ticks[1] > start_ticks[1]:
            others = (ticks[0] - start_ticks[0]) - (own - start_own) * self._ticks_per_s
            result["others_cpu_share"] = round(max(0.0, others / (ticks[1] - start_ticks[1])), 3)
        return result
