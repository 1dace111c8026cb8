"""Proof that a bundle computes what its checkpoint computes (design.md sections 4 and 8).

    compare         the comparator: per-output error statistics, exact token equality (pure)
    parity_runs     the same seeded feeds through the torch model and the bundle (fp32 parity)
    gates           task-level metrics of a reduced precision and their verdicts (pure)
    gate_runs       the gates run: torch vs a reduced-precision bundle
    tolerances      which profile sets the bar, its tolerances and gate limits
    vocab_contract  a pruned vocabulary's cost, counted
    validation      `rtvla-edge validate`: one start, then parity or the gates
"""
