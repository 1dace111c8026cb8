"""The cold-run figures `demo.costs.estimate` scales: one measured `rtvla-edge demo` run.

Source: the cold run named in `stamp` (`RTVLA_EDGE_CACHE=<empty dir> rtvla-edge demo`), its
per-step wall times and its peak RSS (`/usr/bin/time -v`); its output is
benchmarks/results/demo.txt. The probe is `costs.probe_machine` on
the same machine. Re-measure and replace all of it together when a phase changes.
"""

from rtvla_edge.demo.costs import Phase, Probe, Reference

REFERENCE = Reference(
    machine="Intel Xeon, 2 cores (AVX-512, AMX)",
    stamp="cold run 2026-12-15T11:31Z, the side-by-side lanes and teacher export; "
          "other processes used 1% of the machine's CPU meanwhile; probe measured at its start",
    probe=Probe(python_mops=35.0, gemm_gflops=162.0),
    phases=(
        Phase("student init", 2.9, "gemm", "student checkpoint", "student"),
        Phase("student export", 67.6, "python", "student bundle", "student"),
        Phase("student validate", 9.9, "gemm", None, "student"),  # every run, warm ones too
        # The reduced-precision rows, from the next cold run (2026-12-15T13:03Z, same machine, probe
        # Python 36 / GEMM 176; its teacher export took 186.5 s, 15% longer than this reference's).
        Phase("student int8", 40.4, "gemm", "student int8 bundle", "student"),
        Phase("student int4", 42.2, "gemm", "student int4 bundle", "student"),
        Phase("teacher init", 24.5, "gemm", "teacher checkpoint", "teacher"),
        Phase("teacher export", 162.5, "python", "teacher bundle", "teacher"),
    ),
    # What profiling took in that run: one timed teacher run per mode (10.3 s vision, 12.8 s
    # KV-cached, 28.2 s as shipped) after one shared warm-up, the student's 20 per mode, the limits.
    profile_min_s=106.8,
    # /usr/bin/time's maximum RSS of the run (the teacher lane; the student lane's child peaked at
    # ~2.9 GB beside it). No warm run measured yet: the cold peak stands for it.
    peak_rss_cold_bytes=9_604_456 * 1024,
    peak_rss_warm_bytes=9_604_456 * 1024,
    teacher_parameters=939_599_108,
    others_cpu_share=0.01,
)
