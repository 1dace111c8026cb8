"""The held-out text of the language gates: read through the bounded reader, refused by name."""

import os

import pytest

from rtvla_edge.core.errors import FileFormatError, HeldOutTextError, InputError
from rtvla_edge.validate.held_out import MAX_TEXT_BYTES, MIN_TOKENS, held_out_text


def test_the_shipped_default_is_text_and_hashed():
    text = held_out_text()
    assert text.source == "the shipped default (texts/held-out.txt)"
    assert len(text.text.split()) > 200 and len(text.sha256) == 64


def test_a_users_file_is_read_whole_and_cut_to_the_decoders_room(tmp_path):
    path = tmp_path / "mine.txt"
    path.write_text("Braking: a cyclist ahead. ", encoding="utf-8")
    text = held_out_text(path)
    assert text.text == "Braking: a cyclist ahead. " and text.source == str(path)
    assert text.token_ids(lambda s: list(range(len(s))), room=5, what="int8") == [0, 1, 2, 3, 4]


def test_each_bad_file_is_refused_with_what_was_expected_and_found(tmp_path):
    big = tmp_path / "big.txt"
    with big.open("wb") as f:
        f.truncate(MAX_TEXT_BYTES + 1)
    cases = {
        tmp_path: f"--text {tmp_path}: expected a regular file, found a directory",
        tmp_path / "none.txt": f"--text {tmp_path / 'none.txt'}: cannot read it (No such file or directory)",
        big: f"--text {big} is {MAX_TEXT_BYTES + 1:,} bytes: expected held-out text of at most {MAX_TEXT_BYTES:,} bytes",
    }
    (tmp_path / "latin1.txt").write_bytes("Stra\xdfe".encode("latin-1"))
    (tmp_path / "empty.txt").write_bytes(b"")
    (tmp_path / "blank.txt").write_bytes(b" \n\t")
    cases[tmp_path / "empty.txt"] = f"--text {tmp_path / 'empty.txt'}: expected text, found an empty file"
    cases[tmp_path / "blank.txt"] = f"--text {tmp_path / 'blank.txt'}: expected text, found only whitespace"
    for path, message in cases.items():
        with pytest.raises(HeldOutTextError) as info:
            held_out_text(path)
        assert str(info.value) == message
    with pytest.raises(HeldOutTextError, match=r"^--text .*latin1.txt is not UTF-8 text \("):
        held_out_text(tmp_path / "latin1.txt")
    assert issubclass(HeldOutTextError, InputError) and issubclass(HeldOutTextError, FileFormatError)


def test_a_device_is_refused_before_a_byte_is_read():
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero on this system")
    with pytest.raises(HeldOutTextError, match=r"^--text /dev/zero: expected a regular file, found a character device$"):
        held_out_text("/dev/zero")


def test_a_text_of_one_token_cannot_be_judged(tmp_path):
    path = tmp_path / "one.txt"
    path.write_text("Stop.")
    with pytest.raises(HeldOutTextError) as info:
        held_out_text(path).token_ids(lambda s: [7], room=64, what="the int4 decoder")
    assert str(info.value) == (f"held-out text {path}: expected at least {MIN_TOKENS} tokens for the int4 decoder, "
                               "found 1")
