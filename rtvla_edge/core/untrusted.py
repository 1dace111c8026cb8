"""The one reader for files a user or a vehicle hands in: bounded bytes, bounded JSON and TOML,
paths kept inside their folder.

    read_bounded(path, limit, ...)      the bytes of a regular file of at most `limit` bytes
    bounded_lines(path, line_limit)     the lines of a regular file of any size, each bounded
    parse_json(data, ...)               JSON, its nesting depth checked before the parser recurses
    read_json(path, limit, ...)         the two, then `core.schema.check` when a schema is given
    read_toml(path, limit, ...)         the same for TOML (tomllib recurses as json does)
    contained(root, relative, ...)      a path a file names, resolved inside `root` or refused

Every refusal is the caller's error class (a `FileFormatError`: LogFormatError, VocabError,
SourceFormatError, ...), its message naming the file (`label`), what was expected and what was
found. Each loader chooses its own size cap, next to the format it reads, because a sane size is a
property of the format (a signature is 200 bytes, a recorder log megabytes).

Why a depth check before parsing: `json.loads` and `tomllib.loads` recurse once per level, so
`[[[[...` a few thousand deep ends in a RecursionError (or, from a thread with a small stack, worse)
that no caller expects. The files read here nest 6 levels at most; MAX_DEPTH leaves room for that
and refuses `[` x 10^5 in linear time, without recursing.
"""

from __future__ import annotations

import json
import os
import re
import stat
import tomllib
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np

from rtvla_edge.core.errors import FileFormatError
from rtvla_edge.core.schema import Node, check

MAX_DEPTH = 32  # nesting levels: the deepest file of ours (a manifest's shapes) has 6
NAME_MAX, PATH_MAX = 255, 4096  # Linux's (and macOS's) limits on a file name and a path
_CHUNK = 1 << 22  # bytes of text whose running depth is summed at once (bounds the scan's memory)

# Whatever cannot open a bracket: strings (their brackets are text) and, in TOML, comments. Each
# alternative is possessive, and an unterminated string swallows the rest of the text, so the scan
# is linear on any input (a plain `"(\\.|[^"])*"` rescans from every quote of a text that never
# closes one: quadratic).
_JSON_TEXT = re.compile(r'"(?:[^"\\]++|\\.)*+"|"[\s\S]*')
_TOML_TEXT = re.compile(r'"""(?:[^"\\]++|\\[\s\S]|"(?!""))*+"""|\'\'\'(?:[^\']++|\'(?!\'\'))*+\'\'\''
                        r'|"(?:[^"\\\n]++|\\.)*+"|\'[^\'\n]*+\'|#[^\n]*+|["\'][\s\S]*')
_STEPS = np.zeros(256, np.int8)
_STEPS[[ord("["), ord("{")]] = 1
_STEPS[[ord("]"), ord("}")]] = -1


def open_regular(path: str | os.PathLike, *, label: str, error: type[FileFormatError]) -> BinaryIO:
    """`path` opened for reading, refused unless it is a regular file (a directory, a device such as
    /dev/zero, a FIFO or a socket never is)."""
    try:
        # O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer, forever.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise error(f"{label}: cannot read it ({exc.strerror})") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise error(f"{label}: expected a regular file, found {_file_kind(mode)}")
    return os.fdopen(fd, "rb")


def read_bounded(path: str | os.PathLike, limit: int, *, label: str, error: type[FileFormatError],
                 kind: str = "a file") -> bytes:
    """The bytes of the regular file at `path`, refused before it is read when it is anything else or
    larger than `limit` bytes; `kind` names what it should be ("a manifest")."""
    with open_regular(path, label=label, error=error) as f:
        size = os.fstat(f.fileno()).st_size
        if size > limit:
            raise error(f"{label} is {size:,} bytes: expected {kind} of at most {limit:,} bytes")
        try:
            data = f.read(limit + 1)  # a file that grows while it is read, or a /proc file of size 0
        except OSError as exc:
            raise error(f"{label}: cannot read it ({exc.strerror})") from None
    if len(data) > limit:
        raise error(f"{label} is more than {limit:,} bytes: expected {kind} of at most {limit:,} bytes")
    return data


def bounded_lines(path: str | os.PathLike, line_limit: int, *, label: str,
                  error: type[FileFormatError]) -> Iterator[bytes]:
    """The lines of the regular file at `path`, each with its newline (the last may lack one: a torn
    write), refused at the first of more than `line_limit` bytes; the file itself may be of any size."""
    with open_regular(path, label=label, error=error) as f:
        for number, line in enumerate(iter(lambda: f.readline(line_limit + 1), b""), start=1):
            if len(line) > line_limit and not line.endswith(b"\n"):
                raise error(f"{label}: line {number:,} is longer than {line_limit:,} bytes")
            yield line


def _file_kind(mode: int) -> str:
    kinds = ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
             (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"))
    return next((name for test, name in kinds if test(mode)), "a special file")


def decode_text(data: bytes, *, label: str, error: type[FileFormatError]) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{label} is not UTF-8 text ({exc})") from None


def nesting_depth(text: str, skipped: re.Pattern = _JSON_TEXT) -> int:
    """The deepest bracket nesting of `text` outside what `skipped` matches (strings, comments)."""
    structure = np.frombuffer(skipped.sub("", text).encode("utf-8", "surrogatepass"), np.uint8)
    depth = deepest = 0
    for start in range(0, len(structure), _CHUNK):
        running = np.cumsum(_STEPS[structure[start:start + _CHUNK]], dtype=np.int64) + depth
        deepest, depth = max(deepest, int(running.max())), int(running[-1])
    return deepest


def check_depth(text: str, *, label: str, kind: str, error: type[FileFormatError], skipped: re.Pattern,
                max_depth: int) -> None:
    depth = nesting_depth(text, skipped)
    if depth > max_depth:
        raise error(f"{label} nests too deeply to be {kind} ({depth:,} levels, expected at most {max_depth})")


def parse_json(data: bytes | str, *, label: str, kind: str, error: type[FileFormatError],
               max_depth: int = MAX_DEPTH) -> object:
    """JSON text or UTF-8 bytes -> Python values; `kind` names what the file should be ("a manifest").

    NaN and Infinity are read as Python reads them (a recorder log keeps a plan that went
    non-finite); a schema's Number refuses them where a value must be finite.
    """
    text = decode_text(data, label=label, error=error) if isinstance(data, bytes) else data
    check_depth(text, label=label, kind=kind, error=error, skipped=_JSON_TEXT, max_depth=max_depth)
    try:
        return json.loads(text)
    except ValueError as exc:  # JSONDecodeError, and an integer of more than 4,300 digits
        raise error(f"{label} is not valid JSON ({exc})") from None


def read_json(path: str | os.PathLike, limit: int, *, label: str, kind: str, error: type[FileFormatError],
              schema: Node | None = None) -> object:
    """`read_bounded`, `parse_json`, then `core.schema.check` against `schema` when one is given."""
    value = parse_json(read_bounded(path, limit, label=label, error=error, kind=kind), label=label, kind=kind,
                       error=error)
    if schema is not None:
        check(value, schema, label=label, error=error)
    return value


def read_toml(path: str | os.PathLike, limit: int, *, label: str, kind: str, error: type[FileFormatError]) -> dict:
    text = decode_text(read_bounded(path, limit, label=label, error=error, kind=kind), label=label, error=error)
    check_depth(text, label=label, kind=kind, error=error, skipped=_TOML_TEXT, max_depth=MAX_DEPTH)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{label} is not valid TOML ({exc})") from None


def contained(root: Path, relative: object, *, subject: str, folder: str, error: type[FileFormatError],
              base: Path | None = None) -> Path:
    """`base / relative` (base defaults to `root`), resolved with symlinks followed; refused unless it
    is a relative path without a '..' part that stays inside `root`.

    `subject` names the path in messages with the file and field it came from ("bundle b: graph
    file 'x.onnx'"); `folder` names `root` ("the bundle directory"). Plain `os.path` rather than
    pathlib: a recorder log asks this of every frame, and pathlib's parsing was most of its cost.
    """
    if not isinstance(relative, str) or not relative or "\0" in relative:
        raise error(f"{subject}: expected a non-empty path inside {folder}, found {relative!r:.80}")
    try:
        encoded = os.fsencode(relative)
    except UnicodeEncodeError:  # JSON's "\ud800": a lone surrogate no file name can hold
        raise error(f"{subject}: expected a path inside {folder}, found characters no file name can hold") from None
    if os.path.isabs(relative):
        raise error(f"{subject} is an absolute path; expected one inside {folder}")
    parts = encoded.split(b"/")
    if max(map(len, parts)) > NAME_MAX or len(encoded) > PATH_MAX:
        # the filesystem's own limits: past them every stat raises ENAMETOOLONG, which no caller expects
        raise error(f"{subject} is longer than a path may be ({NAME_MAX} bytes a name, {PATH_MAX} in all)")
    inside = os.path.realpath(root)
    path = os.path.realpath(os.path.join(base or root, relative))
    if os.path.commonpath([inside, path]) != inside:
        raise error(f"{subject} escapes {folder}")
    if b".." in parts:
        raise error(f"{subject} has a '..' part; expected a plain path inside {folder}")
    return Path(path)
