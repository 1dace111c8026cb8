"""The cold-run figures `demo.costs.estimate` scales: one measured `rtvla-edge demo` run.

Source: the run named in `stamp` (`RTVLA_EDGE_CACHE=<empty dir> rtvla-edge demo --json`), its
`demo.steps_s`, `demo.actual` and `demo.plan.probe`; the warm peak from a warm run right after.
Re-measure and replace all of it together when a phase changes: the probe must come from the same
run as the phases, or the scaling compares two machines' moods.
"""

from rtvla_edge.demo.costs import Phase, Probe, Reference

REFERENCE = Reference(
    machine="Intel Xeon, 2 cores (AVX-512, AMX), shared with other light work",
    stamp="PROVISIONAL: 2026-12-15 09:30Z cold run of the previous version under heavy load",
    probe=Probe(python_mops=30.0, gemm_gflops=100.0),
    phases=(
        Phase("student init", 5.8, "gemm", "student checkpoint", "student"),
        Phase("student export", 106.7, "python", "student bundle", "student"),
        Phase("student validate", 42.3, "gemm", "student bundle", "student"),
        Phase("teacher init", 34.1, "gemm", "teacher checkpoint", "teacher"),
        Phase("teacher export", 999.6, "python", "teacher bundle", "teacher"),
    ),
    profile_min_s=259.1,
    peak_rss_cold_bytes=10_327_748 * 1024,
    peak_rss_warm_bytes=10_327_748 * 1024,
    teacher_parameters=939_000_000,
)
