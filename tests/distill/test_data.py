"""The sample contract, the synthetic targets, the folder format and its typed errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtvla_edge.core.errors import DistillDataError
from rtvla_edge.core.profiles import load_profile
from rtvla_edge.distill.data import (
    IM_END_ID,
    PAD_ID,
    DataFolder,
    SyntheticData,
    batch_indices,
    check_data,
    collate,
    synthetic_targets,
    write_folder,
)

CONTRACT = {"image": (np.uint8, (56, 112, 3)), "teacher_image": (np.uint8, (56, 112, 3)),
            "speed": (np.float32, (1,)), "target_points": (np.float32, (2, 2)), "path": (np.float32, (20, 2)),
            "speed_waypoints": (np.float32, (10, 2)), "commentary_ids": (np.int64, None),
            "commentary_mask": (np.bool_, None)}


def test_synthetic_samples_follow_the_contract(samples):
    for sample in samples[:4]:
        assert set(sample) == set(CONTRACT)
        for key, (dtype, shape) in CONTRACT.items():
            assert sample[key].dtype == dtype and (shape is None or sample[key].shape == shape), key
        assert sample["commentary_ids"][-1] == IM_END_ID and sample["commentary_mask"].all()


def test_synthetic_targets_are_consistent_geometry():
    path, speed_waypoints, commentary = synthetic_targets(5.0, np.array([[10.0, 3.0], [20.0, 8.0]]))
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert np.allclose(steps, 1.0, atol=1e-3)  # 1 m of arc; the chord is within 1 mm of it
    assert np.allclose(path[0], 0) and (path[1:, 1] > 0).all()  # y right: the arc bends right
    radius = (10.0 ** 2 + 3.0 ** 2) / (2 * 3.0)  # the circle through the origin and (10, 3)
    assert np.allclose(np.linalg.norm(path - [0, radius], axis=1), radius, atol=1e-3)
    assert (np.diff(np.linalg.norm(speed_waypoints, axis=1)) >= 0).all()
    assert list(commentary[:2]) == [19389, 1290] and commentary[-1] == IM_END_ID  # "Turn right", <|im_end|>
    straight, _, words = synthetic_targets(0.0, np.array([[15.0, 0.0], [30.0, 0.0]]))
    assert np.allclose(straight, np.stack([np.arange(20), np.zeros(20)], axis=1), atol=1e-6)
    assert list(words[:2]) == [10850, 7678]  # "Go straight"


def test_student_and_teacher_views_come_from_the_same_frame_at_each_size():
    student, teacher = load_profile("rtvla-tiny").config, load_profile("simlingo").config
    sample = SyntheticData(1, student, teacher)[0]
    assert sample["image"].shape == (56, 112, 3) and sample["teacher_image"].shape == (448, 896, 3)
    # The same crop at two sizes: the teacher's view shrunk to the student's matches it closely.
    import cv2

    shrunk = cv2.resize(sample["teacher_image"], (112, 56), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(shrunk - sample["image"]).mean() < 12


def test_folder_round_trip(tmp_path, configs):
    student = configs[0]
    teacher = load_profile("simlingo").config  # another resolution: the teacher's view is stored
    data = SyntheticData(3, student, teacher, seed=4)
    folder = DataFolder(write_folder(tmp_path / "data", data, source="test"))
    assert len(folder) == 3 and folder.teacher_hw == (448, 896)
    assert (tmp_path / "data" / "shard-00000" / "teacher_image.npy").is_file()
    for i in range(3):
        expected, found = data[i], folder[i]
        assert set(found) == set(expected)
        assert all(np.array_equal(found[k], expected[k]) for k in expected if not k.startswith("commentary"))
        n = int(found["commentary_mask"].sum())  # the shard pads answers to its longest
        assert np.array_equal(found["commentary_ids"][:n], expected["commentary_ids"]) and n == len(expected["commentary_ids"])
    check_data(folder, student, teacher, "test")


def test_same_views_are_stored_once(tmp_path, configs, samples):
    write_folder(tmp_path / "data", samples[:2], source="test")
    assert not (tmp_path / "data" / "shard-00000" / "teacher_image.npy").exists()
    sample = DataFolder(tmp_path / "data")[1]
    assert np.array_equal(sample["teacher_image"], samples[1]["image"])


def test_collate_pads_commentary_to_the_longest_answer(samples):
    short = {**samples[0], "commentary_ids": np.array([7, IM_END_ID, PAD_ID]), "commentary_mask": np.array([1, 1, 0], bool)}
    long = {**samples[1], "commentary_ids": np.array([1, 2, 3, IM_END_ID]), "commentary_mask": np.ones(4, bool)}
    batch = collate([short, long])
    assert batch["commentary_ids"].tolist() == [[7, IM_END_ID, PAD_ID, PAD_ID], [1, 2, 3, IM_END_ID]]
    assert batch["commentary_mask"].tolist() == [[True, True, False, False], [True] * 4]
    assert batch["image"].shape == (2, 56, 112, 3) and batch["path"].shape == (2, 20, 2)


def test_batch_indices_are_a_pure_function_covering_each_epoch():
    first_epoch = [i for step in range(4) for i in batch_indices(step, 3, 12, seed=5)]
    assert sorted(first_epoch) == list(range(12))
    assert batch_indices(2, 3, 12, seed=5) == batch_indices(2, 3, 12, seed=5)
    assert batch_indices(4, 3, 12, seed=5) != first_epoch[:3]  # a new permutation per epoch


def test_folder_errors_are_typed_and_name_the_problem(tmp_path, configs, samples):
    with pytest.raises(DistillDataError, match="index.json"):
        DataFolder(tmp_path / "missing")
    root = write_folder(tmp_path / "data", samples[:2], source="test")
    with pytest.raises(DistillDataError, match="non-empty"):
        write_folder(root, samples[:2], source="test")

    np.save(root / "shard-00000" / "path.npy", np.zeros((2, 19, 2), np.float32))
    with pytest.raises(DistillDataError, match=r"path.npy: expected float32 \(2, 20, 2\)"):
        DataFolder(root)
    np.save(root / "shard-00000" / "path.npy", np.full((2, 20, 2), np.nan, np.float32))
    with pytest.raises(DistillDataError, match="non-finite"):
        DataFolder(root)[0]

    index = json.loads((root / "index.json").read_text())
    (root / "index.json").write_text(json.dumps({**index, "format_version": 99}))
    with pytest.raises(DistillDataError, match="version 1"):
        DataFolder(root)


def test_data_for_other_resolutions_is_refused(tmp_path, configs, samples):
    folder = DataFolder(write_folder(tmp_path / "data", samples[:1], source="test"))
    with pytest.raises(DistillDataError, match=r"image is \(56, 112, 3\), the models need \(224, 448, 3\)"):
        check_data(folder, load_profile("rtvla-small").config, configs[1], "data")
