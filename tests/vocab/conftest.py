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
    from rtvla_edge.runtime.tokenizer import load_tokenizer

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


# --- a pruned tiny-student bundle whose vocabulary is constructed so the answer is known --------------
# It keeps every id the tiny student's unrestricted greedy commentary uses on the parity inputs
# except sample 0's first token, so the full head's unrestricted argmax falls outside the set at
# least at (sample 0, step 0).
SAMPLES = 2  # the parity inputs are seeded: the same 2 scenes here and in export's parity


def required_ids(cfg, tokenizer) -> set[int]:
    return set(cfg.language.prompt_ids) | set(cfg.language.stop_ids) | {i for i in tokenizer.special_ids() if i < 151655}


@pytest.fixture(scope="session")
def student(tiny_ckpt):
    from rtvla_edge.models.checkpoint import load_checkpoint

    return load_checkpoint(tiny_ckpt).model


@pytest.fixture(scope="session")
def visual_tokens(student, tiny_bundle):
    import torch

    from rtvla_edge.runtime.manifest import open_bundle
    from rtvla_edge.validate.parity_runs import driving_feed

    with torch.no_grad():  # preprocessed as the bundle's manifest says, as parity does
        feed = driving_feed(open_bundle(tiny_bundle), SAMPLES, None)
        return student(**{k: torch.from_numpy(v) for k, v in feed.items()})["visual_tokens"]


@pytest.fixture(scope="session")
def unrestricted(student, visual_tokens):
    from rtvla_edge.validate.parity_runs import PARITY_TOKENS

    return student.explain(visual_tokens, PARITY_TOKENS, stop_ids=()).tokens


@pytest.fixture(scope="session")
def constructed(student, unrestricted, tokenizer, tmp_path_factory):
    """(vocabulary file, its Vocabulary, the id left out)."""
    from rtvla_edge.runtime.vocabulary import Vocabulary

    left_out = int(unrestricted[0, 0])
    required = required_ids(student.cfg, tokenizer)
    assert left_out not in required  # a random decoder's first pick is an ordinary token
    ids = tuple(sorted((set(unrestricted.flatten().tolist()) - {left_out}) | required))
    vocab = Vocabulary(ids, tokenizer.sha256, tokenizer.size)
    path = vocab.save(tmp_path_factory.mktemp("vocab") / "vocab.json")
    return path, vocab, left_out


@pytest.fixture(scope="session")
def pruned(tiny_ckpt, constructed, tokenizer_path, tmp_path_factory):
    """ExportResult of the tiny student pruned to the constructed vocabulary (fp32)."""
    from rtvla_edge.exporters.bundle import export_bundle

    return export_bundle(tiny_ckpt, tmp_path_factory.mktemp("pruned") / "bundle", tokenizer=tokenizer_path,
                         vocab=constructed[0], samples=SAMPLES)
