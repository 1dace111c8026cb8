"""Reduced precision: the ladder fp32 -> fp16 -> int8 -> int4, as graph passes on a verified fp32
bundle, each result proven by task-level gates against the fp32 checkpoint (design.md section 8;
the gates themselves are `rtvla_edge.validate.gates`).

    precision      the ladder as data; which target runs which precision
    language       decoder/resampler weights as MatMulNBits (8/4-bit), LM head, shared embedding table
    driving        the driving graph as static QDQ int8 (calibrated), some nodes kept fp32 by
    sensitivity    a best-first search over groups of nodes for the shortest list to keep fp32
    candidates     the backends that search measures on: every one the bundle is gated on
    qdq_units      the driving graph's QDQ building blocks
    fp16           fp16 graphs for GPU targets (norms, softmax, residual sums kept fp32)
    rewrites       exact respellings applied before a pass (RMSNorm as onnxruntime fuses it)
    calibration    calibration feeds: seeded synthetic scenes or a folder of frames
    convert        one graph at a precision: the pass that makes it, its manifest entry and metadata
    derive         a derived bundle on disk: the fp32 bundle's contract, each graph at its precision
    judge          the trained-decoder judge (SmolLM2-135M-Instruct): token agreement per precision
    bundle         derive / export a reduced-precision bundle, gated, published atomically
    auto           --precision auto: measure every precision here, keep per graph the fastest that passes
"""
