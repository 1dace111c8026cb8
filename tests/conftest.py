"""Shared fixtures: tiny random models made in-process (no downloads)."""

from __future__ import annotations

import pytest

from rtvla_edge.models import init_random
from rtvla_edge.profiles import load_profile


@pytest.fixture(scope="session")
def tiny_student():
    return init_random(load_profile("rtvla-tiny").config, seed=0)
