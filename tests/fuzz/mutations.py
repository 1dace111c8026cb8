"""Hypothesis strategies that turn a valid file into hostile variants of it.

Every loader's inputs start from a valid file (so most of a generated input still parses, and the
checks behind the parser are reached) and are mutated twice over: structurally (a JSON value swapped
for a wrong type, a huge number, a path that escapes, a bomb of nesting, a key dropped or added; an
image header claiming another size; a GGUF count set absurd) and then byte by byte (truncated,
flipped, spliced). Nothing here knows what a loader accepts: the property is only that it answers
with the project's typed error or not at all.
"""

from __future__ import annotations

import copy
import json
import struct

from hypothesis import strategies as st

DEEP = "@@deep-nesting@@"  # stands for a nesting bomb until the text is written (json.dumps would recurse)

HOSTILE = [True, False, None, 0, -1, 1, 576.9, "576", "", "true", 10**30, -(10**30), 2**63, 2**64, 1e308,
           float("inf"), float("-inf"), float("nan"), [], {}, [[[[[]]]]], {"a": {"b": {"c": {}}}},
           "../../../etc/passwd", "/etc/passwd", "/dev/zero", "a/../../b", "frames/../../x.jpg", "x" * 5000,
           "\u0000", "\udcff", [0] * 1000]
# Copied on every draw: a drawn [] or {} is edited in place by later mutations of the same document.
# No subnormal floats: the suite's runners flush denormals on the thread they run on (FTZ/DAZ, see
# runtime/denormals.py), where Hypothesis refuses to draw them.
SCALARS = st.one_of(st.sampled_from(HOSTILE).map(copy.deepcopy), st.integers(),
                    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False), st.text(max_size=30),
                    st.booleans(), st.none())


def _paths(doc) -> list[tuple]:
    """Every path (keys and indices) into a parsed JSON document, the root included; iterative."""
    out, stack = [], [((), doc)]
    while stack and len(out) < 5000:
        path, value = stack.pop()
        out.append(path)
        items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
        stack.extend((path + (key,), item) for key, item in items)
    return out


def _set(doc, path, value):
    if not path:
        return value
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    parent[path[-1]] = value
    return doc


@st.composite
def json_document(draw, doc, *, max_ops: int = 3):
    """`doc` (parsed JSON) with 1-`max_ops` structural mutations, written as JSON text (bytes)."""
    doc = copy.deepcopy(doc)
    depth = draw(st.sampled_from([40, 1000, 100_000]))
    for _ in range(draw(st.integers(1, max_ops))):
        path = draw(st.sampled_from(_paths(doc)))
        op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add", "deep", "repeat"]))
        target = _get(doc, path)
        if op == "replace":
            doc = _set(doc, path, draw(SCALARS))
        elif op == "delete" and path:
            parent = _get(doc, path[:-1])
            del parent[path[-1]]
        elif op == "add" and isinstance(target, dict):
            target[draw(st.sampled_from(["extra", "", "__proto__", "frames", "ids"]))] = draw(SCALARS)
        elif op == "deep":
            doc = _set(doc, path, DEEP)
        elif op == "repeat" and isinstance(target, list) and target:  # up to 1,000 items, a large real file's
            doc = _set(doc, path, target * max(2, 1000 // len(target)))
    text = json.dumps(doc)
    return text.replace(json.dumps(DEEP), "[" * depth + "]" * depth).encode("utf-8", "surrogatepass")


def _get(doc, path):
    for key in path:
        doc = doc[key]
    return doc


@st.composite
def bytes_mutated(draw, data: bytes, *, max_ops: int = 4):
    """`data` with 0-`max_ops` byte-level edits: flip, set, insert, delete, duplicate a span, truncate."""
    data = bytearray(data)
    for _ in range(draw(st.integers(0, max_ops))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "duplicate", "truncate"]))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        span = draw(st.integers(1, 64))
        if op == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and data:
            data[at] = draw(st.sampled_from([0x00, 0xFF, ord("["), ord("{"), ord('"'), ord("\\"), ord("\n")]))
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=span))
        elif op == "delete":
            del data[at:at + span]
        elif op == "duplicate":
            data[at:at] = data[at:at + span] * draw(st.integers(1, 100))
        elif op == "truncate":
            del data[at:]
    return bytes(data)


def hostile_json(doc):
    """A valid JSON document mutated in structure, then (sometimes) in bytes."""
    return json_document(doc).flatmap(bytes_mutated)


@st.composite
def image_header_claims(draw, jpeg: bytes):
    """A JPEG whose frame header (SOF0) claims another size: the camera's, a little off, or a bomb."""
    at = jpeg.find(b"\xff\xc0")
    side = st.one_of(st.sampled_from([0, 1, 48, 64, 65535, 60000, 16385, 4096]), st.integers(0, 65535))
    height, width = draw(side), draw(side)
    return jpeg[:at + 5] + struct.pack(">HH", height, width) + jpeg[at + 9:]


def hostile_image(jpeg: bytes):
    return st.one_of(image_header_claims(jpeg), st.just(jpeg)).flatmap(bytes_mutated)


@st.composite
def u64_fields(draw, data: bytes, offsets: list[int]):
    """`data` with a u64 at one of `offsets` (a count, a length) set to an absurd or random value."""
    at = draw(st.sampled_from(offsets))
    absurd = st.sampled_from([0, 1, 2**31, 2**32 - 1, 2**40, 2**63, 2**64 - 1])
    value = draw(st.one_of(absurd, st.integers(0, 2**64 - 1)))
    return data[:at] + struct.pack("<Q", value) + data[at + 8:]


def hostile_binary(data: bytes, offsets: list[int]):
    return st.one_of(u64_fields(data, offsets), st.just(data)).flatmap(bytes_mutated)


def hostile_yaml(doc):
    """YAML: the JSON mutations (JSON is YAML), or an alias bomb ("billion laughs") around the document."""
    laughs = ('a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
              + "".join(f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)}]\n"
                        for i in range(8)))
    bomb = st.just(laughs.encode() + b"model: " + json.dumps(doc["model"]).encode() + b"\n")
    return st.one_of(json_document(doc), bomb).flatmap(bytes_mutated)
