"""The fuzz harness in CI: every loader of a file handed in, 200 generated inputs each (derandomized:
the same inputs on every run), each accepted or refused with an RtvlaError within 1 s of CPU and 100 MB.
`benchmarks/fuzz.py` runs the same loaders with 10,000 inputs each and keeps the figures."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, Phase, given, settings

from tests.fuzz.harness import ALL, BOUND_MB, BOUND_S, Workspace

EXAMPLES = 200


@pytest.mark.parametrize("loader", ALL, ids=[loader.name for loader in ALL])
def test_every_input_is_accepted_or_refused_with_a_typed_error_in_bounds(loader, tmp_path_factory):
    workspace = Workspace(loader, tmp_path_factory.mktemp("fuzz"))
    workspace.warm_up()
    seen = []

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              phases=[Phase.generate, Phase.shrink], suppress_health_check=list(HealthCheck))
    @given(loader.mutate(workspace.seed))
    def holds(data: bytes):
        outcome = workspace.run(data)
        seen.append(outcome.result)
        assert not outcome.untyped, outcome.result
        assert outcome.cpu_seconds < BOUND_S, f"{outcome.cpu_seconds:.2f} s of CPU"
        assert outcome.megabytes < BOUND_MB, f"{outcome.megabytes:.0f} MB"

    holds()
    assert len(seen) >= EXAMPLES  # Hypothesis ran them all (none was discarded)
