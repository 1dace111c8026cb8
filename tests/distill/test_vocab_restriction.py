"""`distill --vocab`: the language losses and rollouts run over the kept ids only."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from rtvla_edge.core.errors import ConfigError, DistillDataError
from rtvla_edge.distill.data import IM_END_ID, collate
from rtvla_edge.distill.features import TextStates
from rtvla_edge.distill.restrict import VocabRestriction
from rtvla_edge.distill.schedule import TrainOptions
from rtvla_edge.distill.steps import STEP_LOSSES, frozen_visual_tokens, student_rollout
from rtvla_edge.distill.trainer import distill
from rtvla_edge.runtime.vocabulary import Vocabulary
from tests.distill.conftest import make_student, make_teacher

VOCAB_SIZE = 151655


def kept_ids(config, samples) -> tuple[int, ...]:
    answers = {int(t) for s in samples for t in s["commentary_ids"][s["commentary_mask"]]}
    return tuple(sorted(answers | set(config.language.prompt_ids) | set(config.language.stop_ids) | {100, 200}))


def test_text_states_keep_only_the_kept_columns_and_map_targets_to_positions():
    head = torch.nn.Linear(4, 10, bias=False)
    states = TextStates(hidden=torch.randn(1, 3, 4), targets=torch.tensor([[7, 2, 9]]),
                        target_mask=torch.tensor([[True, True, False]]), head=head)
    restricted = VocabRestriction((2, 5, 7), 10, "v.json").text_states(states)
    assert restricted.targets.tolist() == [[2, 0, 0]]  # 7 -> position 2, 2 -> 0; 9 is masked out
    rows = states.hidden[0]
    assert torch.equal(restricted.head(rows), head(rows)[:, [2, 5, 7]])


def test_a_target_outside_the_set_is_a_data_error():
    states = TextStates(hidden=torch.randn(1, 2, 4), targets=torch.tensor([[7, 3]]),
                        target_mask=torch.tensor([[True, True]]), head=torch.nn.Linear(4, 10))
    with pytest.raises(DistillDataError) as info:
        VocabRestriction((2, 7), 10, "v.json").text_states(states)
    assert str(info.value) == ("commentary target ids [3] are outside v.json (2 ids): build the vocabulary from this "
                               "data (rtvla-edge vocab build --from-data)")


def test_the_restricted_language_loss_is_cross_entropy_over_the_kept_set(configs, samples):
    student, teacher, batch = make_student(configs[0]), make_teacher(configs[1], opinionated=True), collate(samples[:4])
    ids = kept_ids(configs[0], samples)
    restriction = VocabRestriction(ids, VOCAB_SIZE)
    with torch.no_grad():
        _, full = STEP_LOSSES["2"](student, teacher, None, batch, TrainOptions())
        _, pruned = STEP_LOSSES["2"](student, teacher, None, batch, TrainOptions(), vocab=restriction)
        # By hand: the student's full logits at the answer positions, restricted to the kept columns.
        from rtvla_edge.distill.features import student_text_states

        states = student_text_states(student, frozen_visual_tokens(student, batch["image"]),
                                     batch["commentary_ids"], batch["commentary_mask"])
        b, p = states.target_mask.nonzero(as_tuple=True)
        logits = states.logits_at(b, p)[:, list(ids)]
        targets = torch.tensor([ids.index(int(t)) for t in states.targets[b, p]])
        expected = F.cross_entropy(logits, targets)
    assert float(pruned["language_gt"]) == pytest.approx(float(expected), rel=1e-5)
    assert float(pruned["language_gt"]) < float(full["language_gt"])  # the mass outside the set is gone
    assert float(pruned["language_gt"]) <= torch.log(torch.tensor(float(len(ids)))) + 0.5


def test_restricted_rollouts_say_only_kept_ids(configs, samples):
    student = make_student(configs[0])
    batch = collate(samples[:2])
    ids = torch.tensor(kept_ids(configs[0], samples))
    tokens, mask = student_rollout(student, frozen_visual_tokens(student, batch["image"]), 12, keep_ids=ids)
    assert torch.isin(tokens, ids).all()
    free, _ = student_rollout(student, frozen_visual_tokens(student, batch["image"]), 12)
    assert not torch.isin(free, ids).all()  # a random decoder left alone says ids outside the set


def test_distill_records_the_vocabulary_and_a_resume_without_it_is_refused(configs, samples, tmp_path):
    from rtvla_edge.distill.state import load_state, state_path
    from rtvla_edge.models.checkpoint import load_checkpoint

    student, teacher = make_student(configs[0]), make_teacher(configs[1])
    vocab = Vocabulary(kept_ids(configs[0], samples), "t" * 64, 151669)
    options = TrainOptions(steps=1, batch=2, vocab_sha256=vocab.sha256)
    distill(student, teacher, samples, tmp_path / "s.pt", ("2",), options, metadata={}, vocab=vocab)
    assert load_checkpoint(tmp_path / "s.pt").metadata["distill"]["vocab_sha256"] == vocab.sha256
    # Continuing the stage (2 steps now) without the vocabulary would change its loss trajectory.
    state = load_state(state_path(tmp_path / "s.pt"))
    with pytest.raises(ConfigError, match=rf"^resume: stage 2 ran with vocab_sha256='{vocab.sha256}'; continue it"):
        distill(student, teacher, samples, tmp_path / "s.pt", ("2",), TrainOptions(steps=2, batch=2), metadata={},
                resume=state)
    with pytest.raises(ConfigError, match="vocab_sha256 must be the hash of the vocabulary passed"):
        distill(student, teacher, samples, tmp_path / "t.pt", ("2",), TrainOptions(steps=1, batch=2), metadata={},
                vocab=vocab)


def test_distill_files_refuses_data_outside_the_vocabulary(configs, tmp_path):
    from rtvla_edge.distill.data import SyntheticData, write_folder
    from rtvla_edge.distill.trainer import distill_files
    from rtvla_edge.models.checkpoint import init_checkpoint

    data = write_folder(tmp_path / "data", SyntheticData(2, *configs, seed=0), source="test")
    teacher = init_checkpoint("simlingo-tiny", tmp_path / "teacher.pt", seed=0).path
    language = configs[0].language
    vocab = Vocabulary(tuple(sorted(set(language.prompt_ids) | set(language.stop_ids) | {IM_END_ID})), "t" * 64, 151669)
    path = vocab.save(tmp_path / "v.json")
    with pytest.raises(DistillDataError, match=rf"^data {data}: commentary target ids \[\d+, .*\] are outside "
                                               rf"{path} \({len(vocab)} ids\): build the vocabulary from this data"):
        distill_files(teacher, "rtvla-tiny", data, tmp_path / "s.pt", "2", TrainOptions(steps=1), vocab_path=path)
