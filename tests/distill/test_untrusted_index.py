"""A distillation folder's index and a teacher-targets index: types and ranges named, shard folders
kept inside, the counts they state held to the arrays they index."""

from __future__ import annotations

import json

import pytest

from rtvla_edge.core.errors import DistillDataError, TeacherTargetsError
from rtvla_edge.distill.data import DataFolder
from rtvla_edge.distill.targets import TeacherTargets, data_sha256
from tests.fuzz.import_loaders import build_distill_data, build_teacher_targets


def edit(path, change):
    index = json.loads(path.read_text())
    change(index)
    path.write_text(json.dumps(index))
    return path


@pytest.mark.parametrize("change, message", [
    (lambda i: i["shards"][0].update(dir="../../elsewhere"), "shards[0].dir '../../elsewhere' escapes the data folder"),
    (lambda i: i["shards"][0].update(dir="/etc"), "shards[0].dir '/etc' is an absolute path"),
    (lambda i: i.update(student_hw=[56.0, 112]), "field 'student_hw[0]': expected an int in [1, 16385), found 56.0"),
    (lambda i: i.update(samples=True), "field 'samples': expected an int >= 0, found true"),
    (lambda i: i.pop("shards"), "field 'shards' is missing"),
    (lambda i: i.update(samples=4, shards=i["shards"] * 2), "shards[1].dir 'shard-00000' repeats shards[0]"),
])
def test_a_malformed_data_index_names_the_field(tmp_path, change, message):
    index = edit(build_distill_data(tmp_path), change)
    with pytest.raises(DistillDataError) as info:
        DataFolder(index.parent)
    assert str(info.value).startswith(f"data {index}") and message in str(info.value)
    with pytest.raises(DistillDataError, match="data .*index.json"):
        data_sha256(index.parent)  # the teacher-targets identity reads the same checked index


@pytest.mark.parametrize("change, message", [
    (lambda i: i["shards"][0].update(dir="../data"), "shards[0].dir '../data' escapes the targets folder"),
    (lambda i: i.update(temperature="1.0"), "field 'temperature': expected a finite number in (0, inf], found \"1.0\""),
    (lambda i: i.update(samples=3), "says 3 samples, its shards hold 2"),
    (lambda i: (i.update(samples=5), i["shards"][0].update(samples=5)),
     "expected float32 (5,) + ..., found float32 (2, 20, 2)"),
    (lambda i: i.update(samples=4, shards=i["shards"] * 2), "shards[1].dir 'shard-00000' repeats shards[0]"),
    (lambda i: i.pop("kept_mass"), "field 'kept_mass' is missing"),
])
def test_a_malformed_teacher_targets_index_names_the_field(tmp_path, change, message):
    index = edit(build_teacher_targets(tmp_path), change)
    with pytest.raises(TeacherTargetsError) as info:
        TeacherTargets(index.parent)
    assert str(info.value).startswith("teacher targets ") and message in str(info.value)
