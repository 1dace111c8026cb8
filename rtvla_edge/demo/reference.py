"""The cold-run figures `demo.costs.estimate` scales: one measured `rtvla-edge demo` run.

Source: the cold run named in `stamp` (`RTVLA_EDGE_CACHE=<empty dir> rtvla-edge demo`), its
per-step wall times and its peak RSS (`/usr/bin/time -v`); its output is
benchmarks/results/demo-xeon-busy-lanes.txt. The probe is `costs.probe_machine` on
the same machine. Re-measure and replace all of it together when a phase changes.
"""

from rtvla_edge.demo.costs import Phase, Probe, Reference

REFERENCE = Reference(
    machine="Intel Xeon, 2 cores (AVX-512, AMX)",
    stamp="cold run 2026-12-15T10:04Z, before the side-by-side teacher export; "
          "other processes used 59% of the machine's CPU meanwhile, so these are busy-machine figures; "
          "probe measured 10:22Z",
    probe=Probe(python_mops=35.3, gemm_gflops=174.1),
    phases=(
        Phase("student init", 4.8, "gemm", "student checkpoint", "student"),
        Phase("student export", 146.7, "python", "student bundle", "student"),
        Phase("student validate", 45.0, "gemm", None, "student"),  # every run, warm ones too
        Phase("teacher init", 41.5, "gemm", "teacher checkpoint", "teacher"),
        Phase("teacher export", 416.2, "python", "teacher bundle", "teacher"),
    ),
    profile_min_s=353.7,
    # /usr/bin/time's maximum RSS of the run (the teacher lane; the student lane's child peaks at ~2 GB
    # beside the teacher's init and export, not beside its parity peak). No warm run measured yet:
    # the cold peak stands for it.
    peak_rss_cold_bytes=10_282_496 * 1024,
    peak_rss_warm_bytes=10_282_496 * 1024,
    teacher_parameters=939_599_108,
    others_cpu_share=0.59,
)
