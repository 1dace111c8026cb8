"""Declared schemas for JSON (or TOML) read from untrusted files: types, ranges, required and known keys.

    FRAME = Object({"frame_id": Int(0), "speed": Number(), "target_points": List(List(Number(), length=2), length=2)},
                   optional={"note": String(allow_empty=True)})
    check(value, FRAME, label="/logs/a/log.json", error=LogFormatError)

No coercion, ever: JSON's `true` is not an int (Python's bool is one), `576.9` is not an int, `"576"`
is not a number. An int is a number. A Number must be finite unless `finite=False`: Python's json
reads `NaN`, `Infinity` and `1e999` (as inf). The first value that does not fit raises `error` (a
FileFormatError) naming the file, the field's path (`frames[3].target_points[1]`; map entries as
`files['a.onnx']`), what was expected and what was found, with `.field` set to that path.

Why not jsonschema, pydantic or msgspec: this module sits in `core`, which the vehicle image carries
(numpy, opencv and the standard library only), and the messages are the point: each names one
field in the file's own terms, as every loader of this project already did by hand.
"""

from __future__ import annotations

import json
import math
import re

from rtvla_edge.core.errors import FileFormatError


class Refusal:
    """How a node that does not fit raises: `error`, its message in the project's one form."""

    def __init__(self, label: str, error: type[FileFormatError]):
        self.label, self.error = label, error

    def where(self, path: str) -> str:
        return f"{self.label} field {path!r}" if path else self.label

    def wrong(self, path: str, expected: str, found: object):
        raise self.error(f"{self.where(path)}: expected {expected}, found {shown(found)}", path)

    def missing(self, path: str):
        raise self.error(f"{self.where(path)} is missing", path)

    def unknown(self, path: str, known: list[str]):
        raise self.error(f"{self.where(path)} is not a field this reader knows (known: {', '.join(known)})", path)


def shown(value: object) -> str:
    """A found value as the file spells it, cut to 80 characters; containers by kind and size."""
    if isinstance(value, dict):
        return f"an object of {len(value)} field(s)"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    text = json.dumps(value) if isinstance(value, (str, int, float, type(None))) else repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def check(value: object, node: "Node", *, label: str, error: type[FileFormatError], path: str = "") -> None:
    """Raise `error` at the first part of `value` that `node` does not accept."""
    node.check(value, path, Refusal(label, error))


class Node:
    """A schema node: `check` raises through the refusal where `value` does not fit."""

    expected = "anything"

    def check(self, value: object, path: str, refusal: Refusal) -> None:
        raise NotImplementedError


class Anything(Node):
    """Any JSON value (its depth is bounded by the reader): fields the loader does not act on."""

    def check(self, value, path, refusal):
        pass


class Bool(Node):
    expected = "true or false"

    def check(self, value, path, refusal):
        if not isinstance(value, bool):
            refusal.wrong(path, self.expected, value)


class Int(Node):
    """An int in [low, high): never a bool, never a float, whatever its value."""

    def __init__(self, low: int | None = None, high: int | None = None):
        self.low, self.high = low, high
        if low is not None and high is not None:
            self.expected = f"an int in [{low}, {high})"
        elif low is not None:
            self.expected = f"an int >= {low}"
        else:
            self.expected = "an int" if high is None else f"an int < {high}"

    def check(self, value, path, refusal):
        if isinstance(value, bool) or not isinstance(value, int) or (self.low is not None and value < self.low) \
                or (self.high is not None and value >= self.high):
            refusal.wrong(path, self.expected, value)


class Number(Node):
    """An int or float in [low, high] (`open_low`: (low, high]), finite unless `finite=False`."""

    def __init__(self, low: float = -math.inf, high: float = math.inf, *, open_low: bool = False,
                 finite: bool = True):
        self.low, self.high, self.open_low, self.finite = low, high, open_low, finite
        bounded = not (low == -math.inf and high == math.inf)
        self.expected = ("a number (NaN and infinities allowed)" if not finite
                         else f"a finite number in {'(' if open_low else '['}{low:g}, {high:g}]" if bounded
                         else "a finite number")

    def check(self, value, path, refusal):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            refusal.wrong(path, self.expected, value)
        if self.finite and not (math.isfinite(value) and self.low <= value <= self.high
                                and not (self.open_low and value == self.low)):
            refusal.wrong(path, self.expected, value)


class String(Node):
    """A string: non-empty unless `allow_empty`, one of `choices`, or matching `pattern` (described
    by `expected`)."""

    def __init__(self, *, choices=None, pattern: str | None = None, expected: str | None = None,
                 allow_empty: bool = False):
        self.choices, self.allow_empty = choices, allow_empty
        self.pattern = re.compile(pattern) if pattern else None
        self.expected = expected or (f"one of {list(choices)}" if choices is not None
                                     else "a string" if allow_empty else "a non-empty string")

    def check(self, value, path, refusal):
        if not isinstance(value, str) or (not value and not self.allow_empty):
            refusal.wrong(path, "a string" if self.allow_empty else "a non-empty string", value)
        if self.choices is not None and value not in self.choices:
            refusal.wrong(path, self.expected, value)
        if self.pattern is not None and not self.pattern.fullmatch(value):
            refusal.wrong(path, self.expected, value)


class List(Node):
    """A list whose items each fit `item`; `length` exact, or at least `min_length` / at most `max_length`."""

    def __init__(self, item: Node = Anything(), *, length: int | None = None, min_length: int = 0,
                 max_length: int | None = None):
        self.item, self.length, self.min_length, self.max_length = item, length, min_length, max_length
        if length is not None:
            self.expected = f"a list of {length}"
        elif max_length is not None:
            self.expected = f"a list of {min_length} to {max_length}"
        else:
            self.expected = f"a list of at least {min_length}" if min_length else "a list"

    def check(self, value, path, refusal):
        if not isinstance(value, list) or (self.length is not None and len(value) != self.length) \
                or len(value) < self.min_length or (self.max_length is not None and len(value) > self.max_length):
            refusal.wrong(path, self.expected, value)
        for i, item in enumerate(value):
            self.item.check(item, f"{path}[{i}]", refusal)


class Object(Node):
    """An object with `required` and `optional` fields (name -> node). Other fields: refused when
    `extra` is False, ignored when True, each checked against `extra` when it is a node."""

    expected = "an object"

    def __init__(self, required: dict[str, Node], optional: dict[str, Node] | None = None, *,
                 extra: bool | Node = False):
        self.required, self.optional, self.extra = required, optional or {}, extra

    def check(self, value, path, refusal):
        if not isinstance(value, dict):
            refusal.wrong(path, self.expected, value)
        for key in self.required:
            if key not in value:
                refusal.missing(_field(path, key))
        for key, item in value.items():
            node = self.required.get(key) or self.optional.get(key)
            if node is None and self.extra is False:
                refusal.unknown(_field(path, key), [*self.required, *self.optional])
            node = node or (self.extra if isinstance(self.extra, Node) else None)
            if node is not None:
                node.check(item, _field(path, key), refusal)


def _field(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


class Map(Node):
    """An object used as a map: any keys (as `keys` allows), every value fitting `values`; entries are
    named `path['key']`, since keys may hold dots (file names)."""

    expected = "an object"

    def __init__(self, values: Node, *, keys: String = String(), min_length: int = 0):
        self.values, self.keys, self.min_length = values, keys, min_length
        if min_length:
            self.expected = f"an object of at least {min_length} entr{'y' if min_length == 1 else 'ies'}"

    def check(self, value, path, refusal):
        if not isinstance(value, dict) or len(value) < self.min_length:
            refusal.wrong(path, self.expected, value)
        for key, item in value.items():
            self.keys.check(key, f"{path}[{key!r}]", refusal)
            self.values.check(item, f"{path}[{key!r}]", refusal)


class _Mismatch(Exception):
    pass


class _Probe(Refusal):
    """A refusal that only says no: how AnyOf tries each alternative."""

    def __init__(self):
        super().__init__("", FileFormatError)

    def wrong(self, *_):
        raise _Mismatch

    missing = unknown = wrong


class AnyOf(Node):
    """A value that fits one of `nodes` (tried in order)."""

    def __init__(self, *nodes: Node):
        self.nodes = nodes
        self.expected = " or ".join(node.expected for node in nodes)

    def check(self, value, path, refusal):
        for node in self.nodes:
            try:
                node.check(value, path, _Probe())
                return
            except _Mismatch:
                continue
        refusal.wrong(path, self.expected, value)


class Null(Node):
    expected = "null"

    def check(self, value, path, refusal):
        if value is not None:
            refusal.wrong(path, self.expected, value)


def nullable(node: Node) -> Node:
    return AnyOf(node, Null())
