"""Profiling: latency of the student and the teacher on one runtime, against the machine's limits.

    timing.py      the harness: warm-up, timed calls, raw latencies, percentiles, time budgets
    machine.py     measured limits: fp32 GEMM GFLOP/s (numpy and onnxruntime), read bandwidth
    stamp.py       machine, versions, providers, precision, bundle identity, other processes' load
    modes.py       one callable per measured mode, on the runtime's own runners
    eager.py       the PyTorch eager baseline of the student's driving branch
    efficiency.py  achieved fractions of the limits (GFLOPs for driving, weight bytes for decode)
    trace.py       onnxruntime profiler JSON -> time per operator type
    harness.py     `rtvla-edge profile`: everything above in one run -> the report
    report.py      the report as data, a terminal table and Markdown
    plot.py        latency distributions per mode (PNG)
    progress.py    a progress bar per mode on stderr

Target profiles (providers, threads, options) are the runtime's (`runtime.targets`); the seeded
checkpoints and bundles reused across runs are export's (`exporters.cache`).
"""
