"""The cold-run figures `demo.costs.estimate` scales: one measured `rtvla-edge demo` run.

Source: the cold run named in `stamp` (`RTVLA_EDGE_CACHE=<empty dir> rtvla-edge demo`), its
per-step wall times and its peak RSS (`/usr/bin/time -v`); its output is
benchmarks/results/demo.txt. The probe is `costs.probe_machine` on
the same machine. Re-measure and replace all of it together when a phase changes.
"""

from rtvla_edge.demo.costs import Phase, Probe, Reference

REFERENCE = Reference(
    machine="Intel Xeon, 2 cores (AVX-512, AMX)",
    stamp="cold run 2026-12-15T13:30Z, the side-by-side lanes and the int8/int4 rows; "
          "other processes used 2% of the machine's CPU meanwhile; probe measured at its start",
    probe=Probe(python_mops=35.0, gemm_gflops=170.0),
    phases=(
        Phase("student init", 2.3, "gemm", "student checkpoint", "student"),
        Phase("student export", 71.9, "python", "student bundle", "student"),
        Phase("student validate", 11.7, "gemm", None, "student"),  # every run, warm ones too
        Phase("student int8", 39.1, "gemm", "student int8 bundle", "student"),
        Phase("student int4", 46.0, "gemm", "student int4 bundle", "student"),
        Phase("teacher init", 22.8, "gemm", "teacher checkpoint", "teacher"),
        # 22 s more than the 11:31Z cold run's 162.5 s at the same probe figures: this shared host
        # ran slower through it, which the probe (a short Python loop and a GEMM) does not see.
        Phase("teacher export", 184.9, "python", "teacher bundle", "teacher"),
    ),
    # What profiling took in that run: one timed teacher run per mode (9.0 s vision, 9.7 s
    # KV-cached, 22.9 s as shipped) after one shared warm-up, the student's 20 per mode, the limits,
    # and the fp32/int8/int4 rows side by side (5 per mode).
    profile_min_s=102.4,
    # /usr/bin/time's maximum RSS of the run (the teacher lane; the student lane's child peaked at
    # ~4.1 GB beside it). No warm run measured yet: the cold peak stands for it.
    peak_rss_cold_bytes=9_542_456 * 1024,
    peak_rss_warm_bytes=9_542_456 * 1024,
    teacher_parameters=939_599_108,
    others_cpu_share=0.02,
)
