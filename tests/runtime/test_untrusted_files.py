"""Every door of the runtime holds: trusted keys and signature files are read bounded, vocabulary ids
are named when wrong, recorder logs are bounded in size, nesting and work, frames are refused by
their header before decoding, and the shapes a manifest states are checked against the graph."""

from __future__ import annotations

import json
import os
import struct

import cv2
import numpy as np
import pytest

from rtvla_edge.core.errors import BundleError, InputError, LogFormatError, ManifestSchemaError, VocabError
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.log_reader import FrameBound, load_log, read_frame_image, read_log_index
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.recorder import Recorder
from rtvla_edge.runtime.vocabulary import Vocabulary, load_vocabulary
from tests.runtime.test_bundle_verification import read_manifest, rebind, write_manifest


def sparse(path, size: int):
    with open(path, "wb") as f:
        f.truncate(size)  # a file of `size` bytes on paper, none on disk: a cap refuses it from its stat
    return path


# --- signatures and keys ---------------------------------------------------------------------------
def test_a_device_file_as_trusted_key_is_refused_not_read(signed_bundle):
    pytest.importorskip("cryptography")
    with pytest.raises(BundleError) as info:
        open_bundle(signed_bundle, trusted_keys=["/dev/zero"])
    assert str(info.value) == "trusted key /dev/zero: expected a regular file, found a character device"


def test_a_huge_signature_file_is_refused_before_it_is_read(signed_bundle, keys):
    pytest.importorskip("cryptography")
    sparse(signed_bundle / "manifest.sig", 4 << 30)
    with pytest.raises(BundleError) as info:
        open_bundle(signed_bundle, trusted_keys=keys[1])
    assert str(info.value) == (f"bundle {signed_bundle}: manifest.sig is 4,294,967,296 bytes: expected a "
                               f"signature of at most 65,536 bytes")


def test_a_signature_file_of_the_wrong_shape_names_the_field(signed_bundle, keys):
    pytest.importorskip("cryptography")
    (signed_bundle / "manifest.sig").write_text(json.dumps({"format": "rtvla-edge/signature", "algorithm": "rsa",
                                                            "signature": "AAAA"}))
    with pytest.raises(BundleError) as info:
        open_bundle(signed_bundle, trusted_keys=keys[1])
    assert str(info.value) == (f"bundle {signed_bundle}: manifest.sig field 'algorithm': expected one of "
                               f"['ed25519'], found \"rsa\"")


def test_a_huge_manifest_is_refused_before_it_is_read(bundle_copy):
    sparse(bundle_copy / "manifest.json", 1 << 40)
    with pytest.raises(ManifestSchemaError) as info:
        open_bundle(bundle_copy)
    assert str(info.value) == (f"bundle {bundle_copy}: manifest.json is 1,099,511,627,776 bytes: expected a "
                               f"manifest of at most 16,777,216 bytes")


# --- the shapes a manifest states, against the graph ---------------------------------------------------
def test_a_manifest_shape_the_graph_does_not_have_is_a_bundle_error_at_open(bundle_copy):
    manifest = read_manifest(bundle_copy)
    manifest["graphs"]["driving"]["outputs"][0]["shape"] = ["batch", 21, 2]  # the graph's path is (batch, 20, 2)
    rebind(bundle_copy, manifest)  # a consistent forgery of an unsigned bundle: binding and hashes agree
    write_manifest(bundle_copy, manifest)
    open_bundle(bundle_copy)
    with pytest.raises(BundleError) as info:
        DrivingRunner(bundle_copy, warmup=0)
    assert str(info.value) == (f"bundle {bundle_copy}: graph driving (driving.onnx) output 'path': the manifest "
                               f"says float32 ['batch', 21, 2], the graph float32 ['batch', 20, 2]")


def test_a_manifest_dtype_or_a_tensor_the_graph_lacks_is_named(bundle_copy):
    manifest = read_manifest(bundle_copy)
    manifest["graphs"]["resampler"]["inputs"][0]["dtype"] = "float16"
    rebind(bundle_copy, manifest)
    write_manifest(bundle_copy, manifest)
    with pytest.raises(BundleError, match=r"graph resampler \(resampler\.onnx\) input 'visual_tokens': the manifest "
                                          r"says float16 \['batch', 32, 64\], the graph float32 \['batch', 32, 64\]"):
        LanguageRunner(bundle_copy)
    manifest["graphs"]["resampler"]["inputs"][0].update(dtype="float32", name="tokens")
    rebind(bundle_copy, manifest)
    write_manifest(bundle_copy, manifest)
    with pytest.raises(BundleError, match=r"resampler\.onnx has inputs \['visual_tokens'\], the manifest says "
                                          r"\['tokens'\]"):
        LanguageRunner(bundle_copy)


# --- vocabularies ------------------------------------------------------------------------------------
def vocab_file(tmp_path, ids) -> str:
    good = Vocabulary((1, 2, 3), "ab" * 32, 1000).save(tmp_path / "v.json")
    data = json.loads(good.read_text())
    data["ids"] = ids
    good.write_text(json.dumps(data))
    return good


@pytest.mark.parametrize("ids, fault", [
    ([1, 5, 5, 9], "ids[2] = 5 repeats ids[1]"),
    ([1, 9, 5], "ids[2] = 5 comes after ids[1] = 9 (unsorted)"),
    ([], "found none"),
])
def test_a_duplicate_or_unsorted_id_is_named(tmp_path, ids, fault):
    path = vocab_file(tmp_path, ids)
    with pytest.raises(VocabError) as info:
        load_vocabulary(path)
    assert str(info.value) == (f"vocabulary {path}: ids must be a non-empty, sorted list of unique ints >= 0; "
                               f"{fault}")


@pytest.mark.parametrize("ids, found", [([1, -4, 9], "-4"), ([1, True], "true"), ([1, 2.0], "2.0"), ([1, "2"], '"2"')])
def test_a_negative_or_non_int_id_is_named_with_its_position(tmp_path, ids, found):
    path = vocab_file(tmp_path, ids)
    with pytest.raises(VocabError) as info:
        load_vocabulary(path)
    assert str(info.value) == f"vocabulary {path} field 'ids[1]': expected an int >= 0, found {found}"


def test_a_deeply_nested_vocabulary_is_refused(tmp_path):
    path = tmp_path / "v.json"
    path.write_text('{"format": "rtvla-edge/vocab", "kept": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(VocabError) as info:
        load_vocabulary(path)
    assert str(info.value) == (f"vocabulary {path} nests too deeply to be a vocabulary (100,001 levels, expected "
                               f"at most 32)")


# --- recorder logs -----------------------------------------------------------------------------------
def frame(i: int) -> np.ndarray:
    return cv2.GaussianBlur(np.random.default_rng(i).integers(0, 255, (64, 128, 3), dtype=np.uint8), (5, 5), 0)


def record(tmp_path, frames: int = 4):
    recorder = Recorder(max_frames=frames)
    for i in range(frames):
        recorder.record(frame(i), frame_id=100 + i, timestamp=i / 20, speed=3.0,
                        target_points=[[10.0, 0.0], [20.0, 0.0]], plan={"path": np.zeros((20, 2))})
    return recorder.dump(tmp_path / "log")


def edit_log(log, edit):
    header = json.loads((log / "log.json").read_text())
    edit(header)
    (log / "log.json").write_text(json.dumps(header))


def test_a_deeply_nested_log_is_refused(tmp_path):
    log = record(tmp_path)
    (log / "log.json").write_text('{"format": "rtvla-edge/log", "frames": ' + "[" * 50_000 + "]" * 50_000 + "}")
    with pytest.raises(LogFormatError) as info:
        load_log(log)
    assert str(info.value) == (f"{log / 'log.json'} nests too deeply to be a recorder log (50,001 levels, "
                               f"expected at most 32)")


def test_a_log_over_its_cap_is_refused_before_it_is_read(tmp_path):
    log = record(tmp_path)
    sparse(log / "log.json", 65 << 20)
    with pytest.raises(LogFormatError) as info:
        read_log_index(log)
    assert str(info.value) == (f"{log / 'log.json'} is 68,157,440 bytes: expected a recorder log of at most "
                               f"67,108,864 bytes")


@pytest.mark.parametrize("edit, message", [
    (lambda h: h["frames"][2].update(speed="3.0"), "field 'frames[2].speed': expected a finite number, found \"3.0\""),
    (lambda h: h["frames"][1].update(target_points=[[1, 2], [True, 4]]),
     "field 'frames[1].target_points[1][0]': expected a finite number, found true"),
    (lambda h: h["frames"][0].update(timestamp=float("nan")), "field 'frames[0].timestamp': expected a finite number, "
                                                              "found NaN"),
    (lambda h: h["frames"][3]["plan"].update(path=[[1, 2], [3]]),
     "field \"frames[3].plan['path']\": expected a non-empty rectangular list of numbers, or of booleans or a "
     "number"),
    (lambda h: h.update(fps=0), "field 'fps': expected a finite number in (0, inf], found 0"),
])
def test_a_malformed_entry_names_its_field(tmp_path, edit, message):
    log = record(tmp_path)
    edit_log(log, edit)
    with pytest.raises(LogFormatError) as info:
        read_log_index(log)
    assert str(info.value).startswith(f"{log / 'log.json'} {message}")


def test_frames_are_selected_before_the_other_entries_are_checked(tmp_path):
    log = record(tmp_path)
    edit_log(log, lambda h: h["frames"][0].update(speed="not a number", image="../../etc/passwd"))
    (log / "frames" / "000003.jpg").unlink()
    index = read_log_index(log, [(101, 102)])  # entries 0 and 3 are malformed, and not selected
    assert [f.frame_id for f in index.frames] == [101, 102]
    assert [e.frame_id for e in load_log(log, [(101, 101)]).entries] == [101]
    with pytest.raises(LogFormatError, match=r"frames\[0\]\.speed"):
        read_log_index(log, [(100, 100)])
    with pytest.raises(InputError, match=r"^--frames: no logged frame has id 7 \(the log holds frames 100-103\)$"):
        read_log_index(log, [(7, 7)])


def test_a_frame_claiming_more_pixels_than_the_camera_is_refused_before_decoding(tmp_path):
    log = record(tmp_path)
    path = log / "frames" / "000001.jpg"
    data = path.read_bytes()
    at = data.find(b"\xff\xc0")
    path.write_bytes(data[:at + 5] + struct.pack(">HH", 60000, 60000) + data[at + 9:])
    assert path.stat().st_size < 10_000
    frame_1 = read_log_index(log, [(101, 101)]).frames[0]
    with pytest.raises(LogFormatError) as info:
        read_frame_image(frame_1, FrameBound(1024, 512))
    assert str(info.value) == (f"{log / 'log.json'}: frames[1].image: {path}: its header claims 60,000 x 60,000 "
                               f"pixels; expected at most 8,388,608 pixels (16x the camera's 1024 x 512), no side "
                               f"above 16,384; refused before decoding")


def test_a_frame_file_that_is_not_a_regular_file_is_refused(tmp_path):
    log = record(tmp_path)
    (log / "frames" / "000002.jpg").unlink()
    os.mkfifo(log / "frames" / "000002.jpg")
    with pytest.raises(LogFormatError,
                       match=r"frames\[2\]\.image: .*000002\.jpg: expected a regular file, found a FIFO"):
        load_log(log)
