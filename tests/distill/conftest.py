"""Tiny student/teacher pairs and synthetic data for the distillation tests.

The tiny models' matrices are a few dozen wide, so a step is dominated by thread hand-offs:
one intra-op thread makes it several times faster (and stable on a busy CI machine).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from rtvla_edge.core.profiles import load_profile
from rtvla_edge.distill.data import SyntheticData
from rtvla_edge.models import init_random


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def configs():
    """rtvla-tiny and simlingo-tiny, the teacher's decoder at the 4 query / 2 KV heads these tests'
    bounds were set against: the profile went to 2 / 1 heads (a head size of 16, so that its decoder
    exports fused as SimLingo's does), which reseeds its weights; the training bounds are about the
    loop, and should not move with an export-test profile."""
    teacher = load_profile("simlingo-tiny").config
    transformer = dataclasses.replace(teacher.llm.transformer, heads=4, kv_heads=2)
    teacher = dataclasses.replace(teacher, llm=dataclasses.replace(teacher.llm, transformer=transformer))
    return load_profile("rtvla-tiny").config, teacher


@pytest.fixture(scope="session")
def samples(configs):
    """16 synthetic samples, materialised once (a list satisfies the data contract as well)."""
    return list(SyntheticData(16, *configs, seed=0))


def make_teacher(config, opinionated: bool = False):
    """A seeded random tiny teacher; `opinionated` scales its LM head 50x so that its next-token
    distributions are peaked (at 0.02 init they are near-uniform, and any student is already
    within 0.01 nats of them, which leaves a KL nothing to show)."""
    teacher = init_random(config, seed=1)
    if opinionated:
        with torch.no_grad():
            teacher.llm.lm_head.weight.mul_(50)
    return teacher


def make_student(config):
    return init_random(config, seed=0)
