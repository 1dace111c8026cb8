"""The shared Qwen2 tokenizer (../shared/data, present on every developer machine and CI run) and
small commentary texts written by the tests themselves."""

from __future__ import annotations

import pytest

from tests.conftest import SHARED_TOKENIZER

TRAIN_TEXT = """\
Follow the route. Decelerate to stay behind the red car that is to the front in 12.5 meters.
Turn left. Accelerate to drive through the junction.
Turn right. Maintain your current speed.
Go around the construction site. Wait for a gap in the traffic before changing lanes.
"""


@pytest.fixture(scope="session")
def tokenizer_path():
    if not SHARED_TOKENIZER.is_file():
        pytest.skip(f"the shared Qwen2 tokenizer is not at {SHARED_TOKENIZER}")
    return SHARED_TOKENIZER


@pytest.fixture(scope="session")
def tokenizer(tokenizer_path):
    from rtvla_edge.vocab.build import load_tokenizer

    return load_tokenizer(tokenizer_path)


@pytest.fixture(scope="session")
def other_tokenizer(tmp_path_factory):
    """A different (word-level) tokenizer.json: its hash is not the Qwen tokenizer's."""
    from tokenizers import Tokenizer
    from tokenizers.models import WordLevel

    path = tmp_path_factory.mktemp("tokenizers") / "other.json"
    Tokenizer(WordLevel({"[UNK]": 0, "turn": 1, "left": 2}, unk_token="[UNK]")).save(str(path))
    return path


@pytest.fixture
def train_file(tmp_path):
    path = tmp_path / "train.txt"
    path.write_text(TRAIN_TEXT)
    return path
