"""The cold-run figures `demo.costs.estimate` scales: one measured `rtvla-edge demo` run per CPU kind.

Source: the cold run named in each `stamp` (`RTVLA_EDGE_CACHE=<empty dir> rtvla-edge demo`), its
per-step wall times and its peak RSS (`/usr/bin/time -v`); the probe is `costs.probe_machine` on
the same machine. Re-measure and replace a reference all together when a phase changes.

Why one per CPU kind and not one scaled: the probe scales speed, but the int8 recipe itself differs
by CPU (runtime/cpu.py). On an AVX2-only CPU the driving graph carries 7-bit weights, its all-int8
graph misses the gate's budget, and the derivation searches for the nodes to keep fp32: 142.8 s
there against 39.1 s on the AMX Xeon, where no search runs, far beyond the two probes' ratio.
"""

from rtvla_edge.demo.costs import Phase, Probe, Reference

XEON_AMX = Reference(
    machine="Intel Xeon, 2 cores (AVX-512, AMX)",
    # Before the int4 derivation reused the int8 one's graphs (its 46.0 s is now ~10-25 s) and the
    # grouped search: the student lane, which it over-estimates, is not the longer lane there.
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
    profile_s=102.4,
    # /usr/bin/time's maximum RSS of the run (the teacher lane; the student lane's child peaked at
    # ~4.1 GB beside it). No warm run measured yet: the cold peak stands for it.
    peak_rss_cold_bytes=9_542_456 * 1024,
    peak_rss_warm_bytes=9_542_456 * 1024,
    teacher_parameters=939_599_108,
    others_cpu_share=0.02,
)

EPYC_AVX2 = Reference(
    machine="AMD EPYC, 2 cores (AVX2; no VNNI, AMX)",
    stamp="cold run 2026-12-18T16:12Z (benchmarks/results/demo-amd-epyc-s6.txt), the grouped int8 search and "
          "the int4 reuse; other processes used 1% of the machine's CPU meanwhile; probe measured at its start",
    probe=Probe(python_mops=25.0, gemm_gflops=95.0),
    phases=(
        Phase("student init", 2.7, "gemm", "student checkpoint", "student"),
        Phase("student export", 93.3, "python", "student bundle", "student"),
        Phase("student validate", 9.0, "gemm", None, "student"),
        Phase("student int8", 142.8, "gemm", "student int8 bundle", "student"),
        Phase("student int4", 23.6, "gemm", "student int4 bundle", "student"),
        Phase("teacher init", 20.7, "gemm", "teacher checkpoint", "teacher"),
        Phase("teacher export", 274.6, "python", "teacher bundle", "teacher"),
    ),
    profile_s=126.3,  # what profiling took in that run, as XEON_AMX's
    peak_rss_cold_bytes=9_458_512 * 1024,
    peak_rss_warm_bytes=9_458_512 * 1024,
    teacher_parameters=939_599_108,
    others_cpu_share=0.01,
)

EPYC_AVX512 = Reference(
    machine="AMD EPYC, 2 cores (AVX-512, VNNI, BF16; no AMX)",
    # Its own reference because the Xeon's, scaled by the probe, over-read this host (429 s planned
    # for a 309 s run in session 7). Re-measured in session 8 with the fused teacher decoder, the
    # one-pass KV parity and profiling that stops when it knows. The probe is the one the run's plan
    # printed at its start: on this host a fresh cold start reads ~21 M loops/s and ~76 GFLOP/s, a
    # start right after another run ~40 and ~93, so a warm run's plan reads it ~18% short.
    stamp="cold run 2026-12-25T10:42Z (benchmarks/results/demo-amd-epyc-avx512-s8-cold.txt), from a fresh clone; "
          "other processes used 1% of the machine's CPU meanwhile; probe measured at its start",
    probe=Probe(python_mops=21.0, gemm_gflops=76.0),
    phases=(
        Phase("student init", 3.8, "gemm", "student checkpoint", "student"),
        Phase("student export", 70.7, "python", "student bundle", "student"),
        Phase("student validate", 7.3, "gemm", None, "student"),
        Phase("student int8", 50.8, "gemm", "student int8 bundle", "student"),
        Phase("student int4", 23.0, "gemm", "student int4 bundle", "student"),
        Phase("teacher init", 31.8, "gemm", "teacher checkpoint", "teacher"),
        Phase("teacher export", 125.0, "python", "teacher bundle", "teacher"),
    ),
    profile_s=76.9,  # what profiling took in that run (its warm run's: 73.9 s)
    # Cold: the two lanes overlap, so the sum of their peaks (6.1 GB teacher lane and profiling, 3.5 GB
    # student lane) bounds the machine's; warm: the student lane's validation ends before profiling
    # starts, so the larger process alone (/usr/bin/time's maximum RSS of the warm run).
    peak_rss_cold_bytes=9.6e9,
    peak_rss_warm_bytes=5_629_236 * 1024,
    teacher_parameters=939_599_108,
    others_cpu_share=0.01,
)

# By runtime.cpu's int8 fast path. "none" (no AVX2) has no measured run: the AVX2 one is nearest, as
# it too runs the search. Each of the other kinds has a cold run of its own; the Xeon's and the AVX2
# EPYC's predate session 8's faster teacher lane and profiling, so their plans read long until re-measured.
REFERENCES = {"amx": XEON_AMX, "vnni": EPYC_AVX512, "avx2": EPYC_AVX2, "none": EPYC_AVX2}
