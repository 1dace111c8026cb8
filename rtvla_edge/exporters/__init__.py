"""The torch -> ONNX side: one module per graph family, graph passes, and the export pipeline.

    student, teacher, decoder, fused_decoder   the graph families (torch trace, or built from weights)
    onnx_graph, passes, side_by_side           exporting one graph, rewrites, exporting two at once
    bundle       `rtvla-edge export`: checkpoint -> a verified, published bundle
    manifest     the manifest and each graph's metadata, written with every file's hash
    vocabulary   `export --vocab`: the checks before any graph is written
    publishing   the one publish transaction (export and the precision passes)
    cache        seeded checkpoints and bundles reused across runs (the demo, --teacher-profile)

Installed as `rtvla_edge.exporters`, never as a top-level `exporters` (a PyPI package of that name
exists and would collide).
"""
