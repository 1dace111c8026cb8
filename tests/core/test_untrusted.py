"""The one reader for untrusted files: bounded reads, bounded nesting, a schema without coercion,
contained paths, image headers read before any decoder runs."""

from __future__ import annotations

import os
import struct
import time

import cv2
import numpy as np
import pytest

from rtvla_edge.core.errors import FileFormatError, LogFormatError
from rtvla_edge.core.image_header import read_image_header
from rtvla_edge.core.schema import Int, List, Map, Number, Object, String, check, nullable
from rtvla_edge.core.untrusted import bounded_lines, contained, nesting_depth, parse_json, read_bounded, read_toml


class Refused(FileFormatError):
    pass


# --- bounded reads -----------------------------------------------------------------------------------
def test_a_device_file_is_refused_before_it_is_read():
    start = time.perf_counter()
    with pytest.raises(Refused) as info:
        read_bounded("/dev/zero", 1 << 10, label="key /dev/zero", error=Refused)
    assert str(info.value) == "key /dev/zero: expected a regular file, found a character device"
    assert time.perf_counter() - start < 1.0


def test_a_fifo_and_a_directory_are_refused_without_waiting_for_a_writer(tmp_path):
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(Refused, match="^f: expected a regular file, found a FIFO$"):
        read_bounded(tmp_path / "fifo", 10, label="f", error=Refused)
    with pytest.raises(Refused, match="^d: expected a regular file, found a directory$"):
        read_bounded(tmp_path, 10, label="d", error=Refused)
    with pytest.raises(Refused, match=r"^m: cannot read it \(No such file or directory\)$"):
        read_bounded(tmp_path / "missing", 10, label="m", error=Refused)


def test_a_file_over_its_cap_is_refused_by_its_size(tmp_path):
    big = tmp_path / "big"
    with open(big, "wb") as f:
        f.truncate(1 << 40)  # sparse: a terabyte on paper, refused from its stat, never read
    with pytest.raises(Refused) as info:
        read_bounded(big, 64 << 10, label="sig", error=Refused, kind="a signature")
    assert str(info.value) == "sig is 1,099,511,627,776 bytes: expected a signature of at most 65,536 bytes"
    (tmp_path / "ok").write_bytes(b"x" * 10)
    assert read_bounded(tmp_path / "ok", 10, label="ok", error=Refused) == b"x" * 10


def test_lines_are_bounded_one_by_one_and_a_torn_last_line_is_kept(tmp_path):
    path = tmp_path / "rows.jsonl"
    path.write_bytes(b"a\n" + b"b" * 10 + b"\nc")
    assert list(bounded_lines(path, 10, label="rows", error=Refused)) == [b"a\n", b"b" * 10 + b"\n", b"c"]
    path.write_bytes(b"a\n" + b"b" * 11 + b"\n")
    with pytest.raises(Refused, match="^rows: line 2 is longer than 10 bytes$"):
        list(bounded_lines(path, 10, label="rows", error=Refused))


# --- nesting -----------------------------------------------------------------------------------------
def test_deep_json_is_refused_before_the_parser_recurses():
    with pytest.raises(Refused) as info:
        parse_json("[" * 200_000 + "]" * 200_000, label="log.json", kind="a recorder log", error=Refused)
    assert str(info.value) == "log.json nests too deeply to be a recorder log (200,000 levels, expected at most 32)"
    assert parse_json('{"a": [[1], {"b": "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[["}]}', label="x", kind="x",
                      error=Refused) == {"a": [[1], {"b": "[" * 34}]}  # brackets inside strings are text


def test_deep_toml_is_refused_too(tmp_path):
    path = tmp_path / "agent.toml"
    path.write_text('a = "[[[[ in a string"  # and [[[[ in a comment\nb = ' + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(Refused, match=r"^agent nests too deeply to be a config \(5,000 levels, expected at most 32\)$"):
        read_toml(path, 1 << 20, label="agent", kind="a config", error=Refused)


def test_the_depth_scan_is_linear_on_strings_that_never_close():
    text = '"' + '\\"' * 2_000_000  # a quote and two million escaped quotes: no string ever closes
    start = time.perf_counter()
    assert nesting_depth(text) == 0
    assert time.perf_counter() - start < 1.0


def test_invalid_json_and_utf8_are_typed():
    with pytest.raises(Refused, match=r"^v is not valid JSON \(Expecting value: line 1 column 1"):
        parse_json(b"not json", label="v", kind="a vocabulary", error=Refused)
    with pytest.raises(Refused, match="^v is not UTF-8 text"):
        parse_json(b"\xff\xfe{}", label="v", kind="a vocabulary", error=Refused)
    with pytest.raises(Refused, match="Exceeds the limit"):
        parse_json("1" * 5000, label="v", kind="a vocabulary", error=Refused)


# --- the schema: no coercion ---------------------------------------------------------------------------
@pytest.mark.parametrize("value, message", [
    (True, "f field 'n': expected an int in [1, 1025), found true"),
    (576.9, "f field 'n': expected an int in [1, 1025), found 576.9"),
    ("576", 'f field \'n\': expected an int in [1, 1025), found "576"'),
    (None, "f field 'n': expected an int in [1, 1025), found null"),
    ([576], "f field 'n': expected an int in [1, 1025), found a list of 1"),
    (0, "f field 'n': expected an int in [1, 1025), found 0"),
    (10**12, "f field 'n': expected an int in [1, 1025), found 1000000000000"),
])
def test_an_int_is_never_a_bool_a_float_or_a_string(value, message):
    with pytest.raises(Refused) as info:
        check({"n": value}, Object({"n": Int(1, 1025)}), label="f", error=Refused)
    assert str(info.value) == message and info.value.field == "n"


def test_numbers_take_ints_and_refuse_nan_and_infinity_unless_told():
    schema = Object({"x": Number(0.0, 1.0, open_low=True)})
    check({"x": 1}, schema, label="f", error=Refused)
    for bad, shown in ((float("nan"), "NaN"), (float("inf"), "Infinity"), (0, "0"), (True, "true")):
        with pytest.raises(Refused, match=rf"^f field 'x': expected a finite number in \(0, 1\], found {shown}$"):
            check({"x": bad}, schema, label="f", error=Refused)
    check({"x": float("nan")}, Object({"x": Number(finite=False)}), label="f", error=Refused)


def test_fields_are_named_by_their_path_and_unknown_fields_refused():
    schema = Object({"frames": List(Object({"target_points": List(List(Number(), length=2), length=2)}))},
                    {"files": Map(String()), "note": nullable(String())})
    with pytest.raises(Refused) as info:
        check({"frames": [{"target_points": [[1, 2], [3, 4]]}] * 3 + [{"target_points": [[1, 2], [3]]}]},
              schema, label="log.json", error=Refused)
    assert str(info.value) == "log.json field 'frames[3].target_points[1]': expected a list of 2, found a list of 1"
    with pytest.raises(Refused, match=r"field \"files\['a.onnx'\]\": expected a non-empty string, found 7"):
        check({"frames": [], "files": {"a.onnx": 7}}, schema, label="m", error=Refused)
    with pytest.raises(Refused, match=r"^m field 'colour' is not a field this reader knows \(known: frames, files, "
                                      r"note\)$"):
        check({"frames": [], "colour": 1}, schema, label="m", error=Refused)
    with pytest.raises(Refused, match=r"^m field 'frames' is missing$"):
        check({}, schema, label="m", error=Refused)


# --- contained paths -----------------------------------------------------------------------------------
def test_paths_named_in_a_file_stay_inside_its_folder(tmp_path):
    root = tmp_path / "log"
    (root / "frames").mkdir(parents=True)
    (tmp_path / "outside.jpg").write_bytes(b"x")
    (root / "frames" / "link.jpg").symlink_to(tmp_path / "outside.jpg")
    inside = contained(root, "frames/0.jpg", subject="s", folder="the log", error=Refused)
    assert inside == root.resolve() / "frames" / "0.jpg"
    for name, message in (("/etc/passwd", "s is an absolute path; expected one inside the log"),
                          ("../outside.jpg", "s escapes the log"),
                          ("frames/link.jpg", "s escapes the log"),
                          ("frames/../frames/0.jpg", "s has a '..' part; expected a plain path inside the log"),
                          ("a" * 300, "s is longer than a path may be (255 bytes a name, 4096 in all)"),
                          ("", "s: expected a non-empty path inside the log, found ''")):
        with pytest.raises(Refused) as info:
            contained(root, name, subject="s", folder="the log", error=Refused)
        assert str(info.value) == message


# --- image headers -------------------------------------------------------------------------------------
def jpeg(width: int = 64, height: int = 48) -> bytes:
    return cv2.imencode(".jpg", np.full((height, width, 3), 128, np.uint8))[1].tobytes()


def claiming(data: bytes, width: int, height: int) -> bytes:
    at = data.find(b"\xff\xc0")
    return data[:at + 5] + struct.pack(">HH", height, width) + data[at + 9:]


def test_a_header_is_read_without_decoding():
    assert tuple(read_image_header(jpeg(), label="f", error=LogFormatError)) == ("jpeg", 64, 48)
    png = cv2.imencode(".png", np.zeros((7, 9, 3), np.uint8))[1].tobytes()
    assert tuple(read_image_header(png, label="f", error=LogFormatError)) == ("png", 9, 7)
    bomb = claiming(jpeg(), 60000, 60000)
    assert len(bomb) < 1000 and read_image_header(bomb, label="f", error=LogFormatError)[1:] == (60000, 60000)


@pytest.mark.parametrize("data, reason", [
    (b"", "it is empty"),
    (b"GIF89a....", "it starts with b'GIF89a..'"),
    (b"\xff\xd8\xff\xda\x00\x02", "JPEG marker 0xFFDA at byte 3 comes before the frame header (SOF)"),
    (b"\xff\xd8\xff\xe0\x10\x00", "the JPEG segment at byte 2 claims 4096 bytes, 2 remain"),
    (b"\x89PNG\r\n\x1a\n\x00\x00", "a PNG without its IHDR header chunk"),
])
def test_malformed_headers_are_typed(data, reason):
    with pytest.raises(LogFormatError) as info:
        read_image_header(data, label="frame", error=LogFormatError)
    assert str(info.value) == f"frame is not a readable JPEG image (nor PNG): {reason}"
