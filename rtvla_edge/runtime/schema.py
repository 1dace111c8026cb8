"""The manifest's schema: every field the runtime reads, checked once when a bundle is opened.

A manifest that passes `check_manifest` can be read by the rest of the runtime without a KeyError,
TypeError or out-of-range surprise: each failure is a `ManifestSchemaError` whose `field` is the
path of the field at fault (`language.prompt_ids[3]`), saying what was expected and what was
found. Fields the runtime does not act on (descriptions, versions, the parity summary) are not
constrained beyond being JSON.

Declared with `core.schema`, the one schema every loader of an untrusted file uses; the rules that
relate fields (token ids below the decoder's vocabulary size, max_new_tokens within
max_positions) are the schema built from the values they depend on, once those are checked.
"""

from __future__ import annotations

from rtvla_edge.core.errors import ManifestSchemaError
from rtvla_edge.core.schema import (
    AnyOf,
    Int,
    List,
    Map,
    Number,
    Object,
    Refusal,
    String,
    check,
    nullable,
)

DTYPES = ("float32", "float16", "int64", "int32", "uint8", "bool")
INTERPOLATION_NAMES = ("bicubic", "bilinear", "area")  # runtime.preprocess.INTERPOLATIONS' keys
MAX_IMAGE_SIDE = 16384  # px: no camera or model input of this project comes near it
DECODER_DIMS = ("num_layers", "num_kv_heads", "head_dim", "hidden", "vocab_size")
# How a decoder graph attends: absent = the traced ops (any 0/1 mask, any chunk after a past);
# GroupQueryAttention = the fused graph of a reduced-precision bundle (runtime/language.py says what it refuses).
DECODER_ATTENTION = ("traced", "GroupQueryAttention")

SHA256 = String(pattern=r"[0-9a-f]{64}", expected="a lowercase hex sha256 (64 digits)")
TENSOR = Object({"name": String(), "dtype": String(choices=DTYPES),
                 "shape": List(AnyOf(String(), Int(0)))},  # a symbolic dim's name, or a fixed size
                optional={key: String(allow_empty=True) for key in ("unit", "frame", "description")}, extra=True)
GRAPH_FIELDS = {"file": String(), "inputs": List(TENSOR, min_length=1), "outputs": List(TENSOR, min_length=1)}
GRAPH_OPTIONAL = {"external_data": List(String())}


def graph(**specific) -> Object:
    return Object({**GRAPH_FIELDS, **specific}, GRAPH_OPTIONAL, extra=True)


# Graphs by name (`graphs.driving`, ...); the decoder's dims, the teacher's speed text and the tokens
# after its commentary are fields of those graphs alone.
GRAPHS = Object({}, {
    "decoder": Object({**GRAPH_FIELDS, **{key: Int(1) for key in DECODER_DIMS}},
                      {**GRAPH_OPTIONAL, "attention": String(choices=DECODER_ATTENTION)}, extra=True),
    "prefix": graph(speed_text=Object({"integer_digits": Int(1, 10)}, extra=True)),
    "waypoint_heads": graph(after_commentary_ids=List(Int(0))),
}, extra=graph())
PREPROCESS = Object({
    "crop_bottom_fraction": Number(0.0, 0.9),  # a 90 % bonnet leaves no road
    "resize_hw": List(Int(2, MAX_IMAGE_SIDE + 1), length=2),
    "interpolation": String(choices=INTERPOLATION_NAMES),
    "mean": List(Number(), length=3),
    "std": List(Number(0.0, open_low=True), length=3),
}, extra=True)
CAMERA = Object({
    "width": Int(2, MAX_IMAGE_SIDE + 1), "height": Int(2, MAX_IMAGE_SIDE + 1),
    "fov_deg": Number(0.0, 180.0, open_low=True),
    **{key: Number(-100.0, 100.0) for key in ("x", "y", "z")},  # metres from the ego origin; 100 m away is no mount
}, extra=True)
VOCAB = nullable(Object({"file": String(), "ids_sha256": SHA256}, extra=True))  # a pruned decoder's vocabulary
MODEL = Object({"kind": String(choices=("student", "teacher")),
                "checkpoint": Object({"sha256": String()}, extra=True),
                "config": Object({"preprocess": PREPROCESS}, extra=True)}, extra=True)


def check_manifest(root, manifest: dict) -> None:
    """Raise ManifestSchemaError naming the first field the runtime could not use as it is."""
    label = f"bundle {root}: manifest"
    check(manifest, Object({"files": Map(SHA256), "graphs": GRAPHS}, extra=True), label=label,
          error=ManifestSchemaError)
    graphs = manifest["graphs"]
    if not graphs:
        Refusal(label, ManifestSchemaError).wrong("graphs", "at least one graph", graphs)
    vocab = graphs["decoder"]["vocab_size"] if "decoder" in graphs else None
    ids = List(Int(0, vocab))
    language = Object({"prompt_ids": ids, "stop_ids": ids, "max_positions": Int(1), "max_new_tokens": Int(0)},
                      {"vocab": VOCAB}, extra=True)
    check(manifest, Object({"model": MODEL, "camera": CAMERA, "precision": String(), "language": language,
                            "tokenizer": nullable(String())}, extra=True), label=label, error=ManifestSchemaError)
    positions = manifest["language"]["max_positions"]
    check(manifest["language"]["max_new_tokens"], Int(0, positions + 1), label=label, error=ManifestSchemaError,
          path="language.max_new_tokens")
