"""The manifest's schema: every field the runtime reads, checked once when a bundle is opened.

A manifest that passes `check_manifest` can be read by the rest of the runtime without a KeyError,
TypeError or out-of-range surprise: each failure is a `ManifestSchemaError` whose `field` is the
dotted path of the field at fault (`language.prompt_ids[3]`), saying what was expected and what was
found. Fields the runtime does not act on (descriptions, versions, the parity summary) are not
constrained beyond being JSON.

The checks are plain functions rather than a JSON-Schema document: the runtime carries no
`jsonschema`, and several rules relate fields (token ids below the decoder's vocabulary size,
max_new_tokens within max_positions) which are clearer in code.
"""

from __future__ import annotations

import math
import numbers
import re

from rtvla_edge.core.errors import ManifestSchemaError

DTYPES = ("float32", "float16", "int64", "int32", "uint8", "bool")
INTERPOLATION_NAMES = ("bicubic", "bilinear", "area")  # runtime.preprocess.INTERPOLATIONS' keys
SHA256 = re.compile(r"[0-9a-f]{64}")
MAX_IMAGE_SIDE = 16384  # px: no camera or model input of this project comes near it
DECODER_DIMS = ("num_layers", "num_kv_heads", "head_dim", "hidden", "vocab_size")
# How a decoder graph attends: absent = the traced ops (any 0/1 mask, any chunk after a past);
# GroupQueryAttention = the fused graph of a reduced-precision bundle (runtime/language.py says what it refuses).
DECODER_ATTENTION = ("traced", "GroupQueryAttention")


class _Checker:
    def __init__(self, root):
        self.root = root

    def fail(self, field: str, expected: str, found: object) -> None:
        shown = repr(found) if len(repr(found)) <= 80 else repr(found)[:77] + "..."
        raise ManifestSchemaError(
            f"bundle {self.root}: manifest field {field!r}: expected {expected}, found {shown}", field)

    def section(self, value: object, field: str) -> dict:
        if not isinstance(value, dict):
            self.fail(field, "an object", value if value is None else type(value).__name__)
        return value

    def get(self, obj: dict, key: str, field: str):
        if key not in obj:
            raise ManifestSchemaError(f"bundle {self.root}: manifest field {field!r} is missing", field)
        return obj[key]

    def string(self, value: object, field: str, *, choices=None) -> str:
        if not isinstance(value, str) or not value:
            self.fail(field, "a non-empty string", value)
        if choices is not None and value not in choices:
            self.fail(field, f"one of {list(choices)}", value)
        return value

    def integer(self, value: object, field: str, low: int, high: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value >= high):
            self.fail(field, f"an int in [{low}, {high})" if high is not None else f"an int >= {low}", value)
        return value

    def number(self, value: object, field: str, low: float = -math.inf, high: float = math.inf,
               *, open_low: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
                or value < low or value > high or (open_low and value == low):
            self.fail(field, f"a finite number in {'(' if open_low else '['}{low:g}, {high:g}]", value)
        return float(value)

    def array(self, value: object, field: str, *, length: int | None = None, min_length: int = 0) -> list:
        if not isinstance(value, list) or (length is not None and len(value) != length) or len(value) < min_length:
            wanted = f"a list of {length}" if length is not None else f"a list of at least {min_length}"
            self.fail(field, wanted, value if not isinstance(value, list) else f"a list of {len(value)}")
        return value

    def ids(self, value: object, field: str, vocab: int | None, min_length: int = 0) -> None:
        for i, token in enumerate(self.array(value, field, min_length=min_length)):
            self.integer(token, f"{field}[{i}]", 0, vocab)


def check_manifest(root, manifest: dict) -> None:
    """Raise ManifestSchemaError naming the first field the runtime could not use as it is."""
    c = _Checker(root)
    files = c.section(c.get(manifest, "files", "files"), "files")
    for name, digest in files.items():
        if not isinstance(digest, str) or not SHA256.fullmatch(digest):
            c.fail(f"files[{name!r}]", "a lowercase hex sha256 (64 digits)", digest)
    graphs = c.section(c.get(manifest, "graphs", "graphs"), "graphs")
    if not graphs:
        c.fail("graphs", "at least one graph", graphs)
    for name, graph in graphs.items():
        _graph(c, graph, f"graphs.{name}")
    vocab = None
    if "decoder" in graphs:
        vocab = c.get(graphs["decoder"], "vocab_size", "graphs.decoder.vocab_size")
    model = c.section(c.get(manifest, "model", "model"), "model")
    c.string(c.get(model, "kind", "model.kind"), "model.kind", choices=("student", "teacher"))
    checkpoint = c.section(c.get(model, "checkpoint", "model.checkpoint"), "model.checkpoint")
    c.string(c.get(checkpoint, "sha256", "model.checkpoint.sha256"), "model.checkpoint.sha256")
    config = c.section(c.get(model, "config", "model.config"), "model.config")
    _preprocess(c, c.section(c.get(config, "preprocess", "model.config.preprocess"), "model.config.preprocess"))
    _camera(c, c.section(c.get(manifest, "camera", "camera"), "camera"))
    c.string(c.get(manifest, "precision", "precision"), "precision")
    _language(c, c.section(c.get(manifest, "language", "language"), "language"), vocab)
    tokenizer = c.get(manifest, "tokenizer", "tokenizer")
    if tokenizer is not None:
        c.string(tokenizer, "tokenizer")


def _graph(c: _Checker, graph: object, field: str) -> None:
    graph = c.section(graph, field)
    c.string(c.get(graph, "file", f"{field}.file"), f"{field}.file")
    for i, location in enumerate(c.array(graph.get("external_data", []), f"{field}.external_data")):
        c.string(location, f"{field}.external_data[{i}]")
    for kind in ("inputs", "outputs"):
        tensors = c.array(c.get(graph, kind, f"{field}.{kind}"), f"{field}.{kind}", min_length=1)
        for i, tensor in enumerate(tensors):
            _tensor(c, tensor, f"{field}.{kind}[{i}]")
    if field == "graphs.decoder":
        for key in DECODER_DIMS:
            c.integer(c.get(graph, key, f"{field}.{key}"), f"{field}.{key}", 1)
        if "attention" in graph:
            c.string(graph["attention"], f"{field}.attention", choices=DECODER_ATTENTION)
    elif field == "graphs.prefix":  # the teacher's: the runtime refuses speeds it cannot spell
        text = c.section(c.get(graph, "speed_text", f"{field}.speed_text"), f"{field}.speed_text")
        c.integer(c.get(text, "integer_digits", f"{field}.speed_text.integer_digits"),
                  f"{field}.speed_text.integer_digits", 1, 10)
    elif field == "graphs.waypoint_heads":
        c.ids(c.get(graph, "after_commentary_ids", f"{field}.after_commentary_ids"),
              f"{field}.after_commentary_ids", None)


def _tensor(c: _Checker, tensor: object, field: str) -> None:
    tensor = c.section(tensor, field)
    c.string(c.get(tensor, "name", f"{field}.name"), f"{field}.name")
    c.string(c.get(tensor, "dtype", f"{field}.dtype"), f"{field}.dtype", choices=DTYPES)
    for i, dim in enumerate(c.array(c.get(tensor, "shape", f"{field}.shape"), f"{field}.shape")):
        if isinstance(dim, str):
            c.string(dim, f"{field}.shape[{i}]")
        else:
            c.integer(dim, f"{field}.shape[{i}]", 0)
    for key in ("unit", "frame", "description"):
        if key in tensor and not isinstance(tensor[key], str):
            c.fail(f"{field}.{key}", "a string", tensor[key])


def _preprocess(c: _Checker, preprocess: dict) -> None:
    field = "model.config.preprocess"
    fraction = c.get(preprocess, "crop_bottom_fraction", f"{field}.crop_bottom_fraction")
    c.number(fraction, f"{field}.crop_bottom_fraction", 0.0, 0.9)  # a 90 % bonnet leaves no road
    size = c.array(c.get(preprocess, "resize_hw", f"{field}.resize_hw"), f"{field}.resize_hw", length=2)
    for i, side in enumerate(size):
        c.integer(side, f"{field}.resize_hw[{i}]", 2, MAX_IMAGE_SIDE + 1)
    c.string(c.get(preprocess, "interpolation", f"{field}.interpolation"), f"{field}.interpolation",
             choices=INTERPOLATION_NAMES)
    for key, low in (("mean", -math.inf), ("std", 0.0)):
        values = c.array(c.get(preprocess, key, f"{field}.{key}"), f"{field}.{key}", length=3)
        for i, value in enumerate(values):
            c.number(value, f"{field}.{key}[{i}]", low, open_low=key == "std")


def _camera(c: _Checker, camera: dict) -> None:
    for key in ("width", "height"):
        c.integer(c.get(camera, key, f"camera.{key}"), f"camera.{key}", 2, MAX_IMAGE_SIDE + 1)
    c.number(c.get(camera, "fov_deg", "camera.fov_deg"), "camera.fov_deg", 0.0, 180.0, open_low=True)
    for key in ("x", "y", "z"):  # metres from the ego origin; a mount 100 m away is no mount
        c.number(c.get(camera, key, f"camera.{key}"), f"camera.{key}", -100.0, 100.0)


def _language(c: _Checker, language: dict, vocab: int | None) -> None:
    c.ids(c.get(language, "prompt_ids", "language.prompt_ids"), "language.prompt_ids", vocab)
    c.ids(c.get(language, "stop_ids", "language.stop_ids"), "language.stop_ids", vocab)
    positions = c.integer(c.get(language, "max_positions", "language.max_positions"), "language.max_positions", 1)
    c.integer(c.get(language, "max_new_tokens", "language.max_new_tokens"), "language.max_new_tokens", 0,
              positions + 1)
