"""The torch side of export: one module per graph family, plus graph passes.

Installed as `rtvla_edge.exporters`, never as a top-level `exporters` (a PyPI package of that name
exists and would collide).
"""
