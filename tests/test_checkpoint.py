"""The checkpoint contract (design.md section 2): bit-identical round trip, other formats, typed errors."""

from __future__ import annotations

import os
import pickle

import pytest
import torch

from rtvla_edge.core.config import to_dict
from rtvla_edge.core.errors import (
    CheckpointError,
    CheckpointNotFoundError,
    CheckpointTruncatedError,
    ConfigError,
    NonFiniteWeightsError,
    NotACheckpointError,
    StateDictMismatchError,
    UnknownProfileError,
    UnsafeCheckpointError,
)
from rtvla_edge.core.profiles import load_profile
from rtvla_edge.models import build_model
from rtvla_edge.models.checkpoint import FORMAT, init_checkpoint, load_checkpoint, save_checkpoint


@pytest.fixture(scope="module")
def student():
    config = load_profile("rtvla-tiny").config
    torch.manual_seed(0)
    return build_model(config), config


@pytest.fixture(scope="module")
def saved(student, tmp_path_factory):
    model, config = student
    path = tmp_path_factory.mktemp("ckpt") / "student.pt"
    save_checkpoint(path, model, config)
    return path


def raw(path):
    """The checkpoint dict as stored, to tamper with."""
    return torch.load(path, map_location="cpu", weights_only=True)


def assert_same_weights(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].dtype == b[key].dtype, key
        assert torch.equal(a[key], b[key]), key


# --- round trips -----------------------------------------------------------------------------------
def test_round_trip_is_bit_identical(student, saved):
    model, config = student
    loaded = load_checkpoint(saved)
    assert loaded.source_format == "rtvla-edge"
    assert loaded.config == config
    assert loaded.path == saved
    assert not loaded.model.training
    assert_same_weights(model.state_dict(), loaded.model.state_dict())
    with torch.no_grad():
        inputs = model.example_inputs(batch=2, seed=3)
        want, got = model(**inputs), loaded.model(**inputs)
    for name in want:
        assert torch.equal(want[name], got[name]), name


def test_round_trip_teacher(tmp_path):
    config = load_profile("simlingo-tiny").config
    torch.manual_seed(1)
    model = build_model(config)
    save_checkpoint(tmp_path / "teacher.pt", model, config)
    loaded = load_checkpoint(tmp_path / "teacher.pt")
    assert loaded.config == config
    assert_same_weights(model.state_dict(), loaded.model.state_dict())


def test_format_and_metadata(student, tmp_path):
    model, config = student
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, config, metadata={"trained": True, "run": "abc", "steps": [1, 2]},
                    tokenizer_json='{"model": {}}')
    stored = raw(path)
    assert stored["format"] == FORMAT and stored["format_version"] == 1
    assert stored["config"] == to_dict(config)
    meta = load_checkpoint(path).metadata
    assert meta["trained"] is True and meta["run"] == "abc" and meta["steps"] == [1, 2]
    assert meta["torch_version"] == str(torch.__version__) and meta["rtvla_edge_version"]
    assert meta["created"].endswith("+00:00")
    assert load_checkpoint(path).tokenizer_json == '{"model": {}}'


def test_default_metadata_is_untrained(saved):
    assert load_checkpoint(saved).metadata["trained"] is False


def test_metadata_must_stay_weights_only_loadable(student, tmp_path):
    model, config = student
    import numpy as np

    with pytest.raises(TypeError, match="float64"):
        save_checkpoint(tmp_path / "x.pt", model, config, metadata={"loss": np.float64(0.5)})
    assert not (tmp_path / "x.pt").exists()


def test_save_is_atomic(student, tmp_path, monkeypatch):
    model, config = student
    path = tmp_path / "ckpt.pt"
    path.write_bytes(b"previous contents")

    def failing_save(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04 half written")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(CheckpointError, match="No space left") as info:
        save_checkpoint(path, model, config)
    assert type(info.value) is CheckpointError and "ckpt.pt" in str(info.value)
    assert path.read_bytes() == b"previous contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]  # no temp file left


def test_save_leaves_no_temp_file(saved):
    assert sorted(p.name for p in saved.parent.iterdir()) == ["student.pt"]


def test_save_into_missing_directory(student, tmp_path):
    model, config = student
    with pytest.raises(CheckpointError, match="does not exist") as info:
        save_checkpoint(tmp_path / "nope" / "c.pt", model, config)
    assert type(info.value) is CheckpointError


def test_init_checkpoint_is_seeded_and_refuses_to_overwrite(tmp_path):
    a = init_checkpoint("rtvla-tiny", tmp_path / "a.pt", seed=7)
    b = init_checkpoint("rtvla-tiny", tmp_path / "b.pt", seed=7)
    c = init_checkpoint("rtvla-tiny", tmp_path / "c.pt", seed=8)
    assert_same_weights(load_checkpoint(tmp_path / "a.pt").model.state_dict(), b.model.state_dict())
    assert not torch.equal(a.model.decoder.embed_tokens.weight, c.model.decoder.embed_tokens.weight)
    assert a.metadata["trained"] is False and a.metadata["seed"] == 7 and a.metadata["profile"] == "rtvla-tiny"
    with pytest.raises(CheckpointError, match="--force") as info:
        init_checkpoint("rtvla-tiny", tmp_path / "a.pt", seed=9)
    assert type(info.value) is CheckpointError and "a.pt" in str(info.value)
    init_checkpoint("rtvla-tiny", tmp_path / "a.pt", seed=8, force=True)
    assert_same_weights(load_checkpoint(tmp_path / "a.pt").model.state_dict(), c.model.state_dict())


# --- other formats ---------------------------------------------------------------------------------
def test_lightning_checkpoint(student, saved, tmp_path):
    model, _ = student
    path = tmp_path / "epoch=3.ckpt"
    state = {f"model.{k}": v for k, v in raw(saved)["state_dict"].items()}
    torch.save({"state_dict": state, "epoch": 3, "global_step": 120, "pytorch-lightning_version": "2.4.0",
                "optimizer_states": [{"state": {}, "param_groups": [{"lr": 1e-4}]}]}, path)
    loaded = load_checkpoint(path, profile="rtvla-tiny")
    assert loaded.source_format == "lightning"
    assert loaded.metadata["epoch"] == 3 and loaded.metadata["profile"] == "rtvla-tiny"
    assert_same_weights(model.state_dict(), loaded.model.state_dict())


def test_bare_state_dict(student, tmp_path):
    model, _ = student
    path = tmp_path / "weights.pt"
    torch.save(model.state_dict(), path)
    loaded = load_checkpoint(path, profile="rtvla-tiny")
    assert loaded.source_format == "state_dict"
    assert_same_weights(model.state_dict(), loaded.model.state_dict())


def test_profile_from_toml_path(student, tmp_path):
    from importlib import resources

    toml = tmp_path / "mine.toml"
    toml.write_text((resources.files("rtvla_edge") / "profiles" / "rtvla-tiny.toml").read_text())
    path = tmp_path / "weights.pt"
    torch.save(student[0].state_dict(), path)
    assert load_checkpoint(path, profile=str(toml)).config == student[1]


def test_bf16_weights_widen_to_fp32(student, tmp_path):
    model, _ = student
    path = tmp_path / "bf16.pt"
    torch.save({k: v.to(torch.bfloat16) for k, v in model.state_dict().items()}, path)
    weights = load_checkpoint(path, profile="rtvla-tiny").model.state_dict()
    for key, value in model.state_dict().items():
        assert weights[key].dtype == torch.float32
        assert torch.equal(weights[key], value.to(torch.bfloat16).float()), key


@pytest.mark.parametrize("kind", ["lightning", "bare"])
def test_no_profile_for_foreign_format(student, tmp_path, kind):
    path = tmp_path / f"{kind}.pt"
    state = student[0].state_dict()
    torch.save({"state_dict": state} if kind == "lightning" else state, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert type(info.value) is CheckpointError
    message = str(info.value)
    assert f"{kind}.pt" in message and "--profile" in message
    assert ("Lightning" if kind == "lightning" else "bare state dict") in message


def test_profile_disagreeing_with_stored_config(saved):
    with pytest.raises(ConfigError) as info:
        load_checkpoint(saved, profile="rtvla-small")
    assert type(info.value) is ConfigError
    assert "student.pt" in str(info.value) and "'rtvla-small'" in str(info.value)
    assert load_checkpoint(saved, profile="rtvla-tiny").config == load_checkpoint(saved).config


# --- every failure, typed ------------------------------------------------------------------------
def test_missing_file(tmp_path):
    with pytest.raises(CheckpointNotFoundError) as info:
        load_checkpoint(tmp_path / "absent.pt")
    assert type(info.value) is CheckpointNotFoundError
    assert "absent.pt" in str(info.value) and "no such file" in str(info.value)


def test_empty_file(tmp_path):
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointTruncatedError) as info:
        load_checkpoint(tmp_path / "empty.pt")
    assert type(info.value) is CheckpointTruncatedError
    assert "empty.pt" in str(info.value) and "expected a torch archive" in str(info.value)
    assert "empty file (0 bytes)" in str(info.value)


@pytest.mark.parametrize("keep", [0.5, 0.9, 0.999, "2 bytes"])
def test_truncated_file(saved, tmp_path, keep):
    data = saved.read_bytes()
    cut = 2 if keep == "2 bytes" else int(len(data) * keep)  # 2 bytes: b"PK", a prefix of the zip magic
    (tmp_path / "cut.pt").write_bytes(data[:cut])
    with pytest.raises(CheckpointTruncatedError) as info:
        load_checkpoint(tmp_path / "cut.pt")
    assert type(info.value) is CheckpointTruncatedError
    message = str(info.value)
    assert "cut.pt" in message and "expected" in message and f"{cut} bytes" in message


def test_truncated_legacy_pickle(tmp_path):
    path = tmp_path / "legacy.pt"
    torch.save({"w": torch.ones(64)}, path, _use_new_zipfile_serialization=False)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointTruncatedError, match="truncated pickle") as info:
        load_checkpoint(path, profile="rtvla-tiny")
    assert type(info.value) is CheckpointTruncatedError and "legacy.pt" in str(info.value)


def test_text_file(tmp_path):
    (tmp_path / "notes.pt").write_text("hello world\n")
    with pytest.raises(NotACheckpointError) as info:
        load_checkpoint(tmp_path / "notes.pt")
    assert type(info.value) is NotACheckpointError
    message = str(info.value)
    assert "notes.pt" in message and "expected a torch archive" in message and "b'hello wo'" in message


def test_directory(tmp_path):
    with pytest.raises(NotACheckpointError, match="found a directory") as info:
        load_checkpoint(tmp_path)
    assert type(info.value) is NotACheckpointError


@pytest.mark.parametrize("obj, found", [
    ([1, 2, 3], "found a list"),
    (torch.ones(3), "found a Tensor"),
    ({"epoch": 3, "lr": 0.1}, "no tensors"),
    ({}, "no entries"),
    ({"w": torch.ones(2), "epoch": 3}, "1 tensor(s) mixed with values of type int"),
])
def test_not_a_checkpoint(tmp_path, obj, found):
    torch.save(obj, tmp_path / "odd.pt")
    with pytest.raises(NotACheckpointError) as info:
        load_checkpoint(tmp_path / "odd.pt", profile="rtvla-tiny")
    assert type(info.value) is NotACheckpointError
    assert "odd.pt" in str(info.value) and "expected" in str(info.value) and found in str(info.value)


def test_unknown_format_tag_and_version(saved, tmp_path):
    for key, value, found in [("format", "someone-else/v9", "'someone-else/v9'"), ("format_version", 2, "found 2")]:
        obj = raw(saved)
        obj[key] = value
        torch.save(obj, tmp_path / "tag.pt")
        with pytest.raises(NotACheckpointError) as info:
            load_checkpoint(tmp_path / "tag.pt")
        assert type(info.value) is NotACheckpointError
        assert "tag.pt" in str(info.value) and found in str(info.value)


def test_lightning_state_dict_with_non_tensors(student, tmp_path):
    state = {f"model.{k}": v for k, v in student[0].state_dict().items()}
    state["model.step"] = 5
    torch.save({"state_dict": state}, tmp_path / "l.ckpt")
    with pytest.raises(NotACheckpointError, match="'step'") as info:
        load_checkpoint(tmp_path / "l.ckpt", profile="rtvla-tiny")
    assert type(info.value) is NotACheckpointError


class _Malicious:
    """Unpickling this runs exec(), which writes a marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


@pytest.mark.parametrize("legacy", [False, True])
def test_malicious_pickle_is_not_run(tmp_path, legacy):
    marker = tmp_path / "PWNED"
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": {"w": torch.ones(1)}, "payload": _Malicious(marker)}, path,
               _use_new_zipfile_serialization=not legacy)
    with pytest.raises(UnsafeCheckpointError) as info:
        load_checkpoint(path, profile="rtvla-tiny")
    assert type(info.value) is UnsafeCheckpointError
    assert "evil.pt" in str(info.value) and "exec" in str(info.value) and "it was not run" in str(info.value)
    assert not marker.exists()
    # Positive control: the payload is live, so the check above could have failed.
    torch.load(path, weights_only=False)
    assert marker.read_text() == "pwned"


def test_raw_pickle_with_code(tmp_path):
    marker = tmp_path / "PWNED"
    path = tmp_path / "raw.pkl"
    with path.open("wb") as f:
        pickle.dump({"w": _Malicious(marker)}, f, protocol=2)
    with pytest.raises(UnsafeCheckpointError) as info:
        load_checkpoint(path)
    assert type(info.value) is UnsafeCheckpointError and "raw.pkl" in str(info.value)
    assert not marker.exists()


def _tampered(saved, tmp_path, edit) -> os.PathLike:
    obj = raw(saved)
    edit(obj["state_dict"])
    path = tmp_path / "tampered.pt"
    torch.save(obj, path)
    return path


def test_unknown_keys(saved, tmp_path):
    extra = {"extra.weight": torch.ones(2), "extra.bias": torch.ones(2)}
    path = _tampered(saved, tmp_path, lambda sd: sd.update(extra))
    with pytest.raises(StateDictMismatchError) as info:
        load_checkpoint(path)
    assert type(info.value) is StateDictMismatchError
    message = str(info.value)
    assert "tampered.pt" in message and "2 unknown key(s): extra.bias, extra.weight" in message
    assert "missing" not in message


def test_missing_keys_listed_and_counted(saved, tmp_path):
    dropped = sorted(raw(saved)["state_dict"])[:12]
    path = _tampered(saved, tmp_path, lambda sd: [sd.pop(k) for k in dropped])
    with pytest.raises(StateDictMismatchError) as info:
        load_checkpoint(path)
    assert type(info.value) is StateDictMismatchError
    message = str(info.value)
    assert "tampered.pt" in message and "12 missing key(s)" in message and "(2 more)" in message
    assert all(k in message for k in dropped[:10]) and dropped[11] not in message


def test_shape_mismatch(saved, tmp_path):
    key = "decoder.embed_tokens.weight"
    path = _tampered(saved, tmp_path, lambda sd: sd.update({key: torch.zeros(100, 32)}))
    with pytest.raises(StateDictMismatchError) as info:
        load_checkpoint(path)
    assert type(info.value) is StateDictMismatchError
    message = str(info.value)
    assert "tampered.pt" in message and f"{key} (expected (151655, 32), found (100, 32))" in message


def test_integer_tensor_for_a_float_weight(saved, tmp_path):
    key = "vision.pos_embed"
    path = _tampered(saved, tmp_path, lambda sd: sd.update({key: sd[key].to(torch.int64)}))
    with pytest.raises(StateDictMismatchError) as info:
        load_checkpoint(path)
    assert type(info.value) is StateDictMismatchError
    assert "tampered.pt" in str(info.value) and f"{key} (expected torch.float32, found torch.int64)" in str(info.value)


def test_non_finite_weights(saved, tmp_path):
    def poison(sd):
        sd["decoder.embed_tokens.weight"][0, 0] = float("nan")
        sd["vision.pos_embed"].view(-1)[:3] = float("inf")

    path = _tampered(saved, tmp_path, poison)
    with pytest.raises(NonFiniteWeightsError) as info:
        load_checkpoint(path)
    assert type(info.value) is NonFiniteWeightsError
    message = str(info.value)
    assert "tampered.pt" in message and "2 tensor(s)" in message
    assert "decoder.embed_tokens.weight (1 of 4852960 elements)" in message
    assert "vision.pos_embed (3 of" in message


def test_unknown_profile(student, tmp_path):
    torch.save(student[0].state_dict(), tmp_path / "w.pt")
    with pytest.raises(UnknownProfileError) as info:
        load_checkpoint(tmp_path / "w.pt", profile="rtvla-huge")
    assert type(info.value) is UnknownProfileError and "'rtvla-huge'" in str(info.value)


def test_invalid_config_in_checkpoint(saved, tmp_path):
    obj = raw(saved)
    obj["config"]["vision"]["widht"] = 64
    torch.save(obj, tmp_path / "badcfg.pt")
    with pytest.raises(ConfigError) as info:
        load_checkpoint(tmp_path / "badcfg.pt")
    assert type(info.value) is ConfigError
    assert "badcfg.pt" in str(info.value) and "widht" in str(info.value)


def test_architecture_mismatch_reads_as_keys(tmp_path):
    # A teacher's weights under a student profile: every key is wrong; the message stays bounded.
    config = load_profile("simlingo-tiny").config
    torch.save(build_model(config).state_dict(), tmp_path / "teacher.pt")
    with pytest.raises(StateDictMismatchError) as info:
        load_checkpoint(tmp_path / "teacher.pt", profile="rtvla-tiny")
    message = str(info.value)
    assert "missing key(s)" in message and "unknown key(s)" in message and "more)" in message
    assert len(message) < 2000
