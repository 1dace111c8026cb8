"""Shared fixtures: tiny random models and bundles made in-process (no downloads).

Exporting a bundle takes seconds, so the tiny student's checkpoint and bundle are made once per
test session; tests that modify a bundle copy it first (`bundle_copy`).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from rtvla_edge.core.profiles import load_profile
from rtvla_edge.models import init_random

SHARED_TOKENIZER = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "qwen2-tokenizer.json"


@pytest.fixture(scope="session")
def tiny_student():
    return init_random(load_profile("rtvla-tiny").config, seed=0)


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory) -> Path:
    from rtvla_edge.models.checkpoint import init_checkpoint

    path = tmp_path_factory.mktemp("ckpt") / "rtvla-tiny.pt"
    init_checkpoint("rtvla-tiny", path, seed=0)
    return path


@pytest.fixture(scope="session")
def tiny_export(tmp_path_factory, tiny_ckpt):
    """ExportResult of the tiny student, with the shared Qwen2 tokenizer when it is present."""
    from rtvla_edge.exporters.bundle import export_bundle

    out = tmp_path_factory.mktemp("bundles") / "tiny"
    tokenizer = SHARED_TOKENIZER if SHARED_TOKENIZER.is_file() else None
    return export_bundle(tiny_ckpt, out, tokenizer=tokenizer, samples=2)


@pytest.fixture(scope="session")
def tiny_bundle(tiny_export) -> Path:
    """A verified tiny-student bundle directory. Read-only: use `bundle_copy` to modify one."""
    return tiny_export.bundle


@pytest.fixture
def bundle_copy(tiny_bundle, tmp_path) -> Path:
    target = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, target)
    return target


@pytest.fixture
def keys(tmp_path):
    """A fresh Ed25519 key pair: (private key path, public key path, key id). Needs `cryptography`
    (the sign extra): tests using it importorskip it first."""
    from rtvla_edge.signing import generate_keypair

    return generate_keypair(tmp_path / "k.key")


@pytest.fixture
def signed_bundle(bundle_copy, keys):
    """A copy of the tiny bundle, signed with `keys`."""
    from rtvla_edge.signing import sign_bundle

    sign_bundle(bundle_copy, keys[0])
    return bundle_copy
