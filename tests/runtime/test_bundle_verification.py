"""open_bundle refuses every bad bundle class before onnxruntime loads anything, with a typed error
naming what is wrong: a tampered file, a manifest path or external-data location outside the bundle,
an unknown schema version, a missing or malformed manifest."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from rtvla_edge.core.errors import BundleError, BundleIntegrityError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.runtime import onnx_wire as manifest_module
from rtvla_edge.runtime.binding import BINDING_KEY, manifest_digest
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.onnx_wire import external_data_locations


def read_manifest(bundle: Path) -> dict:
    return json.loads((bundle / "manifest.json").read_text())


def write_manifest(bundle: Path, manifest: dict, *, rehash: bool = True) -> None:
    """Write `manifest`, with every listed file's sha256 recomputed: what an attacker or a careless
    script that edits the bundle and "fixes" the hashes would leave behind."""
    if rehash:
        manifest["files"] = {name: sha256_file(bundle / name) if (bundle / name).is_file() else digest
                             for name, digest in manifest["files"].items()}
    (bundle / "manifest.json").write_text(json.dumps(manifest))


def rebind(bundle: Path, manifest: dict) -> None:
    """What a legitimate exporter does after changing the manifest: every graph gets its new digest."""
    digest = manifest_digest(manifest)
    for graph in manifest["graphs"].values():
        model = onnx.load(str(bundle / graph["file"]), load_external_data=False)
        for prop in model.metadata_props:
            if prop.key == BINDING_KEY:
                prop.value = digest
        onnx.save(model, str(bundle / graph["file"]))


def move_weight_to_external_data(graph_path: Path, location: str, data_path: Path) -> str:
    """Rewrite the graph's largest initializer as external data at `location` (bytes at `data_path`)."""
    model = onnx.load(str(graph_path))
    tensor = max(model.graph.initializer, key=lambda t: len(t.raw_data))
    data_path.write_bytes(tensor.raw_data)
    tensor.ClearField("raw_data")
    for key, value in (("location", location), ("offset", "0"), ("length", str(data_path.stat().st_size))):
        entry = tensor.external_data.add()
        entry.key, entry.value = key, value
    tensor.data_location = TensorProto.EXTERNAL
    onnx.save(model, str(graph_path))
    return tensor.name


def test_an_intact_bundle_opens(tiny_bundle):
    bundle = open_bundle(tiny_bundle)
    assert set(bundle.graphs) == {"driving", "resampler", "decoder"}
    assert bundle.path("driving").is_file()


def test_a_tampered_file_is_named(bundle_copy):
    with open(bundle_copy / "driving.onnx", "r+b") as f:
        f.seek(-8, 2)
        f.write(b"\xff" * 8)
    with pytest.raises(BundleIntegrityError, match=r"driving\.onnx was modified after export \(sha256 expected"):
        open_bundle(bundle_copy)
    with pytest.raises(BundleIntegrityError, match=r"driving\.onnx was modified after export"):
        DrivingRunner(bundle_copy)


def test_a_listed_file_that_is_missing_is_named(bundle_copy):
    (bundle_copy / "resampler.onnx").unlink()
    with pytest.raises(BundleIntegrityError, match=r"resampler\.onnx is listed in the manifest but missing"):
        open_bundle(bundle_copy)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["files"].update({"../x": "0" * 64}), r"file '\.\./x' escapes the bundle directory"),
    (lambda m: m["files"].update({"/etc/passwd": "0" * 64}), r"file '/etc/passwd' is an absolute path"),
    (lambda m: m["graphs"]["driving"].update(file="../driving.onnx"), r"graph file '\.\./driving\.onnx' escapes"),
    (lambda m: m["graphs"]["decoder"].update(external_data=["sub/../../w.bin"]),
     r"external-data location 'sub/\.\./\.\./w\.bin' escapes the bundle directory"),
    (lambda m: m.update(tokenizer="../../tokenizer.json"), r"tokenizer '\.\./\.\./tokenizer\.json' escapes"),
])
def test_a_manifest_path_escaping_the_bundle_is_refused(bundle_copy, edit, message):
    manifest = read_manifest(bundle_copy)
    edit(manifest)
    write_manifest(bundle_copy, manifest, rehash=False)
    with pytest.raises(BundleIntegrityError, match=message):
        open_bundle(bundle_copy)


def test_a_symlink_out_of_the_bundle_is_refused(bundle_copy, tmp_path):
    outside = tmp_path / "outside.onnx"
    outside.write_bytes((bundle_copy / "resampler.onnx").read_bytes())
    (bundle_copy / "resampler.onnx").unlink()
    (bundle_copy / "resampler.onnx").symlink_to(outside)
    with pytest.raises(BundleIntegrityError, match=r"file 'resampler\.onnx' escapes the bundle directory"):
        open_bundle(bundle_copy)


def test_onnxruntime_itself_refuses_escaping_external_data(bundle_copy, tmp_path):
    """What onnxruntime 1.32 does on its own with a `../` location: it refuses the session with a
    generic Fail. Older releases loaded it, which is why open_bundle checks the graphs itself."""
    move_weight_to_external_data(bundle_copy / "driving.onnx", "../outside.bin", tmp_path / "outside.bin")
    with pytest.raises(Exception, match="External data path"):
        ort.InferenceSession(str(bundle_copy / "driving.onnx"), providers=["CPUExecutionProvider"])


def test_a_graph_pointing_outside_the_bundle_is_refused_despite_consistent_hashes(bundle_copy, tmp_path):
    # tmp_path/outside.bin lies next to the bundle directory (tmp_path/bundle), not in it.
    name = move_weight_to_external_data(bundle_copy / "driving.onnx", "../outside.bin", tmp_path / "outside.bin")
    write_manifest(bundle_copy, read_manifest(bundle_copy))  # the manifest agrees with every file
    expected = rf"external data '\.\./outside\.bin' of tensor '{name}' in driving\.onnx escapes the bundle"
    with pytest.raises(BundleIntegrityError, match=expected):
        open_bundle(bundle_copy)
    with pytest.raises(BundleIntegrityError, match=expected):
        DrivingRunner(bundle_copy)


def test_an_absolute_external_data_location_is_refused(bundle_copy, tmp_path):
    location = str(tmp_path / "outside.bin")
    move_weight_to_external_data(bundle_copy / "resampler.onnx", location, tmp_path / "outside.bin")
    write_manifest(bundle_copy, read_manifest(bundle_copy))
    with pytest.raises(BundleIntegrityError,
                       match=rf"external data '{location}' of tensor '.+' in resampler\.onnx is an absolute path"):
        open_bundle(bundle_copy)


def test_external_data_inside_the_bundle_must_be_listed_for_its_graph(bundle_copy):
    name = move_weight_to_external_data(bundle_copy / "driving.onnx", "driving.onnx.data",
                                        bundle_copy / "driving.onnx.data")
    manifest = read_manifest(bundle_copy)
    manifest["files"]["driving.onnx.data"] = ""
    write_manifest(bundle_copy, manifest)
    with pytest.raises(BundleIntegrityError, match=rf"external data 'driving\.onnx\.data' of tensor '{name}' in "
                                                   r"driving\.onnx is not a file the manifest lists for this graph"):
        open_bundle(bundle_copy)
    manifest["graphs"]["driving"]["external_data"] = ["driving.onnx.data"]
    rebind(bundle_copy, manifest)
    write_manifest(bundle_copy, manifest)
    open_bundle(bundle_copy)  # listed, hashed and bound: a legitimate large-model bundle


def test_an_unknown_schema_version_is_refused(bundle_copy):
    manifest = read_manifest(bundle_copy)
    manifest["schema_version"] = 3
    write_manifest(bundle_copy, manifest)
    with pytest.raises(BundleError, match=r"manifest schema version 3 is not one this rtvla-edge reads \(expected 2\)"):
        open_bundle(bundle_copy)


def test_a_missing_manifest_is_refused(bundle_copy, tmp_path):
    (bundle_copy / "manifest.json").unlink()
    with pytest.raises(BundleError, match=r"expected a manifest\.json, found none"):
        open_bundle(bundle_copy)
    with pytest.raises(BundleError, match="expected a bundle directory, found nothing"):
        open_bundle(tmp_path / "nowhere")


@pytest.mark.parametrize("text, message", [
    ("{not json", r"manifest\.json is not valid JSON"),
    ("[]", r"expected format 'rtvla-edge/bundle', found 'list'"),
])
def test_an_unreadable_manifest_is_refused(bundle_copy, text, message):
    (bundle_copy / "manifest.json").write_text(text)
    with pytest.raises(BundleError, match=message):
        open_bundle(bundle_copy)


def test_a_malformed_graph_entry_is_a_bundle_error(bundle_copy):
    manifest = read_manifest(bundle_copy)
    del manifest["graphs"]["driving"]["inputs"]
    write_manifest(bundle_copy, manifest)
    with pytest.raises(BundleError, match=r"manifest field 'graphs\.driving\.inputs' is missing"):
        open_bundle(bundle_copy)


def test_a_truncated_graph_with_a_matching_hash_is_not_readable(bundle_copy):
    graph = bundle_copy / "resampler.onnx"
    graph.write_bytes(graph.read_bytes()[:-1000])
    write_manifest(bundle_copy, read_manifest(bundle_copy))
    with pytest.raises(BundleError, match=r"resampler\.onnx: not a readable ONNX model"):
        open_bundle(bundle_copy)


# --- the protobuf reader ---------------------------------------------------------------------------
def test_protobuf_field_numbers_match_onnx():
    messages = {name: getattr(onnx, name) for name in manifest_module.ONNX_MESSAGE_FIELDS}
    for name, fields in manifest_module.ONNX_MESSAGE_FIELDS.items():
        descriptor = messages[name].DESCRIPTOR
        for number, child in fields.items():
            field = descriptor.fields_by_number[number]
            assert field.message_type.name == child, f"{name}.{field.name}"
    tensor = onnx.TensorProto.DESCRIPTOR
    assert tensor.fields_by_name["name"].number == manifest_module.TENSOR_NAME
    assert tensor.fields_by_name["external_data"].number == manifest_module.TENSOR_EXTERNAL_DATA
    entry = onnx.StringStringEntryProto.DESCRIPTOR
    assert (entry.fields_by_name["key"].number, entry.fields_by_name["value"].number) == (
        manifest_module.ENTRY_KEY, manifest_module.ENTRY_VALUE)


def _external(name: str, location: str) -> TensorProto:
    tensor = numpy_helper.from_array(np.ones(2, np.float32), name)
    tensor.ClearField("raw_data")
    entry = tensor.external_data.add()
    entry.key, entry.value = "location", location
    tensor.data_location = TensorProto.EXTERNAL
    return tensor


def test_locations_are_found_in_subgraphs_constants_and_sparse_tensors(tmp_path):
    then = helper.make_graph(
        [helper.make_node("Constant", [], ["c"], value=_external("constant", "a.bin"))], "then", [],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [2])], [_external("then_weight", "b.bin")])
    other = helper.make_graph([helper.make_node("Identity", ["w"], ["d"])], "else", [],
                              [helper.make_tensor_value_info("d", TensorProto.FLOAT, [2])])
    sparse = helper.make_sparse_tensor(_external("sparse_values", "c.bin"),
                                       numpy_helper.from_array(np.array([0, 1], np.int64), "indices"), [4])
    graph = helper.make_graph(
        [helper.make_node("If", ["cond"], ["y"], then_branch=then, else_branch=other)], "g",
        [helper.make_tensor_value_info("cond", TensorProto.BOOL, [])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2])],
        [_external("w", "../escape.bin")], sparse_initializer=[sparse])
    path = tmp_path / "nested.onnx"
    onnx.save(helper.make_model(graph), str(path))
    assert sorted(external_data_locations(path)) == [
        ("constant", "a.bin"), ("sparse_values", "c.bin"), ("then_weight", "b.bin"), ("w", "../escape.bin")]


def test_a_graph_without_external_data_has_no_locations(tiny_bundle):
    for name in ("driving", "resampler", "decoder"):
        assert external_data_locations(tiny_bundle / f"{name}.onnx") == []
