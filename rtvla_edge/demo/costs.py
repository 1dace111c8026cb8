"""What a demo run will cost, said before it starts: time, disk, memory; and a refusal when the
machine cannot take it.

Time comes from per-phase wall times measured on a reference machine of this CPU's int8 kind
(`demo.reference`, each filled from a cold `rtvla-edge demo` run and stamped with it), scaled by a
quick probe of this machine (~0.3 s): a single-threaded Python loop for the phases that are mostly
tracing and graph rewriting (torch's exporter, onnxscript's optimizer), a single-threaded fp32
GEMM for the phases that are mostly arithmetic (random init, parity runs, profiling; they use
every core, and the machines this is for have two). Profiling is a phase like the others: it takes
what it needs (each mode's runs stop once its median is known), cold or warm, so it too is scaled
from the reference run.

Disk is the size of the artefacts not cached yet, from the parameter counts (fp32: 4 bytes per
parameter in the checkpoint and again in the bundle). Memory is the peak measured on the reference
runs (cold, or warm when everything is cached), scaled by the teacher's size. The probe's machine load (other processes' CPU share) is
reported beside the estimate, which assumes an idle machine.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from rtvla_edge.core.errors import ResourceError

GB = 1e9
BYTES_PER_PARAMETER = 4  # fp32 weights, stored once in the checkpoint and once in the bundle
# A reduced-precision student bundle ("student int8 bundle"): rtvla-small's measured sizes over its
# parameters (benchmarks/precision.py: int8 152.5 MB, int4 112.9 MB of 134.7M parameters).
REDUCED_BYTES_PER_PARAMETER = {"int8": 1.13, "int4": 0.84}


def bytes_per_parameter(artefact: str) -> float:
    """Disk per parameter of a missing artefact, "<model> checkpoint|bundle" or "<model> <precision> bundle"."""
    words = artefact.split()
    return REDUCED_BYTES_PER_PARAMETER[words[1]] if len(words) == 3 else BYTES_PER_PARAMETER


@dataclass(frozen=True)
class Probe:
    """This machine's speed on the two kinds of work the demo's phases do, and its load."""

    python_mops: float  # million simple Python loop iterations per second, one thread
    gemm_gflops: float  # torch fp32 GEMM, one thread
    others_cpu_share: float | None = None  # other processes' share of the CPU during the probe

    def to_json(self) -> dict:
        return {"python_mops": round(self.python_mops, 2), "gemm_gflops": round(self.gemm_gflops, 1),
                "others_cpu_share": self.others_cpu_share}


@dataclass(frozen=True)
class Phase:
    """One step of a cold run as measured on the reference machine."""

    name: str  # as `run_demo` names its steps: "teacher export", ...
    seconds: float  # wall time on the reference machine
    scales_with: str  # "python" (single-threaded tracing) or "gemm" (arithmetic on every core)
    artefact: str | None  # the cached artefact whose absence makes it run ("<model> checkpoint|bundle"); None: always
    lane: str  # "student" or "teacher": the two lanes run side by side, one per core


@dataclass(frozen=True)
class Reference:
    machine: str
    stamp: str  # the run the figures come from
    probe: Probe
    phases: tuple[Phase, ...]
    profile_s: float  # what profiling took in the reference run (the same work cold or warm)
    peak_rss_cold_bytes: float  # both lanes together at their peak, on a cold run
    peak_rss_warm_bytes: float  # profiling alone (everything cached)
    teacher_parameters: int  # the teacher's size when the peaks were measured
    others_cpu_share: float = 0.0  # how busy the reference machine was with other work during the run


@dataclass
class Estimate:
    phases: dict[str, float]  # name -> seconds expected here, for the phases this run will do
    build_s: float  # wall of the phases, the two lanes overlapping
    profile_s: float
    total_s: float
    disk_bytes: float  # for the artefacts not cached yet
    peak_rss_bytes: float
    probe: Probe
    reference: Reference
    budget_s: float
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"phases_s": {k: round(v, 1) for k, v in self.phases.items()}, "build_s": round(self.build_s, 1),
                "profile_s": round(self.profile_s, 1), "total_s": round(self.total_s, 1),
                "disk_bytes": int(self.disk_bytes), "peak_rss_bytes": int(self.peak_rss_bytes),
                "probe": self.probe.to_json(), "reference": {"machine": self.reference.machine,
                                                              "stamp": self.reference.stamp,
                                                              "probe": self.reference.probe.to_json()},
                "budget_s": self.budget_s, "notes": list(self.notes)}


def probe_machine(python_loops: int = 200_000, gemm_n: int = 384, seconds: float = 0.15) -> Probe:
    """The machine's speeds, not its momentary load's: the best of many short runs (on a busy
    machine some run while nothing else does), and the load measured beside them."""
    import torch

    from rtvla_edge.profiling.stamp import CpuContention

    contention = CpuContention().start()
    python_s = _best(lambda: _python_loop(python_loops), seconds)
    # One thread: a multi-threaded GEMM on a busy machine waits for its slowest thread's next time
    # slice, and measures the scheduler (runs of 2.8 vs 240 GFLOP/s seen back to back), not the core.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a, b = torch.rand(gemm_n, gemm_n, generator=torch.Generator().manual_seed(0)), torch.rand(gemm_n, gemm_n)
        gemm_s = _best(lambda: torch.mm(a, b), seconds)
    finally:
        torch.set_num_threads(threads)
    load = contention.stop()
    return Probe(python_mops=python_loops / python_s / 1e6, gemm_gflops=2 * gemm_n**3 / gemm_s / 1e9,
                 others_cpu_share=load["others_cpu_share"])


def _best(fn, seconds: float, at_least: int = 3) -> float:
    """The shortest of repeated calls of `fn`, repeated for `seconds` (and `at_least` times)."""
    times, deadline = [], time.perf_counter() + seconds
    while len(times) < at_least or time.perf_counter() < deadline:
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _python_loop(n: int) -> int:
    total = 0
    for i in range(n):
        total += i & 7
    return total


def estimate(reference: Reference, probe: Probe, missing: set[str], sizes: dict[str, int], budget_s: float) -> Estimate:
    """The cost of a run that must make the artefacts in `missing` ("<model> checkpoint|bundle").

    sizes: parameters per model ("student", "teacher"), for disk and memory.
    """
    speed = {"python": reference.probe.python_mops / probe.python_mops,
             "gemm": reference.probe.gemm_gflops / probe.gemm_gflops}
    phases = {p.name: p.seconds * speed[p.scales_with] for p in reference.phases
              if p.artefact is None or p.artefact in missing}
    lanes = {lane: sum(phases.get(p.name, 0.0) for p in reference.phases if p.lane == lane)
             for lane in ("student", "teacher")}
    build_s = max(lanes.values())
    profile_s = reference.profile_s * speed["gemm"]
    disk = sum(bytes_per_parameter(artefact) * sizes[artefact.split()[0]] for artefact in missing)
    # Both peaks are the teacher's weights held in torch and then in onnxruntime: they scale with its size.
    peak = (reference.peak_rss_cold_bytes if missing else reference.peak_rss_warm_bytes) \
        * sizes["teacher"] / reference.teacher_parameters
    notes = []
    now, then = probe.others_cpu_share or 0.0, reference.others_cpu_share
    if abs(now - then) > 0.05:
        # A phase gets about the share of the machine others leave it: scale by the ratio of shares left.
        factor = max(0.05, 1 - then) / max(0.05, 1 - now)
        notes.append(f"other processes use {now:.0%} of this machine's CPU now, {then:.0%} during the reference "
                     f"run: phases take about {factor:.1f}x as long while that lasts (not included above)")
    if build_s + profile_s > budget_s:
        notes.append(f"init/export/validate ({build_s:.0f} s) and profiling ({profile_s:.0f} s) are expected to take "
                     f"{build_s + profile_s:.0f} s: over the {budget_s:.0f} s budget on this machine")
    return Estimate(phases=phases, build_s=build_s, profile_s=profile_s, total_s=build_s + profile_s,
                    disk_bytes=disk, peak_rss_bytes=peak, probe=probe, reference=reference, budget_s=budget_s,
                    notes=notes)


def available_memory_bytes() -> float | None:
    """MemAvailable (what can be allocated without swapping), or None where it cannot be read."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import psutil

        return float(psutil.virtual_memory().available)
    except ModuleNotFoundError:
        return None


def free_disk_bytes(path: Path) -> float:
    """Free space on the filesystem that will hold `path` (its nearest existing parent)."""
    existing = Path(path).absolute()
    while not existing.exists():
        existing = existing.parent
    return float(shutil.disk_usage(existing).free)


def check_resources(plan: Estimate, cache: Path, *, free_disk: float | None = None,
                    available_memory: float | None = None) -> None:
    """Refuse, before anything is written, a run this machine cannot hold (ResourceError).

    free_disk / available_memory: measured here when not given (tests give them).
    """
    free_disk = free_disk_bytes(cache) if free_disk is None else free_disk
    if plan.disk_bytes > free_disk:
        raise ResourceError(f"demo: needs {plan.disk_bytes / GB:.1f} GB of free disk under {cache} for the "
                            f"checkpoints and bundles it has not cached yet; found {free_disk / GB:.1f} GB free "
                            f"(set RTVLA_EDGE_CACHE to a roomier filesystem)")
    if available_memory is None:
        available_memory = available_memory_bytes()
    if available_memory is not None and plan.peak_rss_bytes > available_memory:
        raise ResourceError(f"demo: needs about {plan.peak_rss_bytes / GB:.1f} GB of memory at its peak (measured "
                            f"on {plan.reference.machine}); found {available_memory / GB:.1f} GB available "
                            f"(MemAvailable): close other programs or use a larger machine")


def format_estimate(plan: Estimate) -> str:
    ref = plan.reference
    lines = [f"demo plan: about {plan.total_s:.0f} s of a {plan.budget_s:.0f} s budget, "
             f"{plan.disk_bytes / GB:.1f} GB of disk, {plan.peak_rss_bytes / GB:.1f} GB of memory at the peak"]
    for lane, beside in (("student", " (beside the teacher's, on the other core)"), ("teacher", "")):
        steps = [f"{p.name.split(' ', 1)[1]} ~{plan.phases[p.name]:.0f} s" for p in ref.phases
                 if p.lane == lane and p.name in plan.phases]
        lines.append(f"  {lane} lane{beside}: " + (", ".join(steps) if steps else "cached, nothing to build"))
    lines.append(f"  profile: ~{plan.profile_s:.0f} s (each mode's runs stop once its median is known)")
    lines.append(f"  scaled from a cold run on {ref.machine} ({ref.stamp}) by this machine's probe: "
                 f"Python {plan.probe.python_mops:.0f} vs {ref.probe.python_mops:.0f} M loops/s, "
                 f"GEMM {plan.probe.gemm_gflops:.0f} vs {ref.probe.gemm_gflops:.0f} GFLOP/s")
    lines += [f"  note: {note}" for note in plan.notes]
    return "\n".join(lines)


def render_costs(demo: dict) -> list[str]:
    """The report's last demo lines: what the run cost against what the plan said."""
    actual, plan = demo["actual"], demo.get("plan")
    peak = actual["peak_rss_teacher_lane_bytes"] + actual["peak_rss_student_lane_bytes"]

    def versus(key: str, scale: float, unit: str) -> str:
        return f" (estimated {plan[key] / scale:.1f} {unit})" if plan else ""

    share = actual["machine_load"].get("others_cpu_share")
    return [
        f"  cost: wall {actual['wall_s']:.0f} s{versus('total_s', 1, 's')}; disk written "
        f"{actual['disk_bytes'] / GB:.1f} GB{versus('disk_bytes', GB, 'GB')}; peak RSS "
        f"{actual['peak_rss_teacher_lane_bytes'] / GB:.1f} GB (teacher lane and profiling) + "
        f"{actual['peak_rss_student_lane_bytes'] / GB:.1f} GB (student lane) <= {peak / GB:.1f} GB"
        f"{versus('peak_rss_bytes', GB, 'GB')}",
        "  other processes' CPU share during the run: " + ("unknown" if share is None else f"{share:.0%}"),
    ]
