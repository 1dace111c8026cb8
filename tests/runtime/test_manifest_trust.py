"""manifest.json is trusted only as far as it is verified: schema-checked once on open (typed errors
naming the field), bound to the hashed graphs (an edited field is caught), and, with trusted keys,
signed (Ed25519)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtvla_edge.core.errors import BundleError, BundleIntegrityError, ManifestSchemaError, SignatureError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.runtime.binding import BINDING_KEY, manifest_digest
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.language import LanguageRunner
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.onnx_wire import append_metadata_prop, metadata_props
from rtvla_edge.runtime.signature import SIGNATURE_NAME

pytest.importorskip("cryptography", reason="signed bundles need the `sign` extra (in the test extra)")
from cryptography.hazmat.primitives.asymmetric import ed25519  # noqa: E402


def read(bundle: Path) -> dict:
    return json.loads((bundle / "manifest.json").read_text())


def write(bundle: Path, manifest: dict) -> None:
    (bundle / "manifest.json").write_text(json.dumps(manifest))


# --- the binding -----------------------------------------------------------------------------------
def test_every_graph_carries_the_manifests_digest(tiny_bundle):
    manifest = read(tiny_bundle)
    for graph in manifest["graphs"].values():
        assert dict(metadata_props(tiny_bundle / graph["file"]))[BINDING_KEY] == manifest_digest(manifest)


def test_onnx_reads_the_appended_metadata(tiny_bundle):
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(tiny_bundle / "driving.onnx"), load_external_data=False)
    assert {p.key: p.value for p in model.metadata_props}[BINDING_KEY] == manifest_digest(read(tiny_bundle))


@pytest.mark.parametrize("edit", [
    lambda m: m["model"]["config"]["preprocess"].update(crop_bottom_fraction=0.30000000000000004),  # one bit
    lambda m: m["model"]["config"]["preprocess"].update(interpolation="bilinear"),
    lambda m: m["camera"].update(fov_deg=90.0),
    lambda m: m["language"]["prompt_ids"].__setitem__(0, 872),
    lambda m: m["graphs"]["driving"]["outputs"][0].update(unit="ft"),
])
def test_an_edited_field_the_runtime_acts_on_is_refused(bundle_copy, edit):
    """The reported case: a one-bit edit of the crop fraction changed every plan and validate said PASS."""
    manifest = read(bundle_copy)
    edit(manifest)
    write(bundle_copy, manifest)
    with pytest.raises(BundleIntegrityError, match=r"manifest\.json was modified after export: its digest"):
        open_bundle(bundle_copy)
    with pytest.raises(BundleIntegrityError, match="modified after export"):
        DrivingRunner(bundle_copy, warmup=0)


def test_the_unbound_parity_summary_and_a_graph_with_a_second_digest(bundle_copy):
    manifest = read(bundle_copy)
    manifest["parity"]["passed"] = "not acted on"  # outside the digest: the runtime never reads it
    write(bundle_copy, manifest)
    open_bundle(bundle_copy)
    append_metadata_prop(bundle_copy / "driving.onnx", BINDING_KEY, "0" * 64)
    manifest["files"]["driving.onnx"] = sha256_file(bundle_copy / "driving.onnx")
    write(bundle_copy, manifest)
    with pytest.raises(BundleIntegrityError, match=r"driving\.onnx carries 2 manifest digests"):
        open_bundle(bundle_copy)


def test_validate_preprocesses_from_the_manifest_and_flags_a_forged_one(bundle_copy, tiny_ckpt):
    """A consistently forged manifest (digest rewritten in every graph, hashes fixed) passes the
    hashes, but validate compares what the runtime acts on with the checkpoint's config."""
    from rtvla_edge.validate.validation import validate_bundle

    manifest = read(bundle_copy)
    manifest["model"]["config"]["preprocess"]["crop_bottom_fraction"] = 0.25
    digest = manifest_digest(manifest)
    for graph in manifest["graphs"].values():
        path = bundle_copy / graph["file"]
        import onnx  # the forger's tool

        model = onnx.load(str(path))
        for prop in model.metadata_props:
            if prop.key == BINDING_KEY:
                prop.value = digest
        onnx.save(model, str(path))
        manifest["files"][graph["file"]] = sha256_file(path)
    write(bundle_copy, manifest)
    result = validate_bundle(bundle_copy, tiny_ckpt, samples=1)
    assert not result.report.passed
    assert result.report.failures()[-1] == ("manifest preprocess.crop_bottom_fraction is 0.25, the checkpoint's "
                                            "config says 0.3")


# --- the schema ------------------------------------------------------------------------------------
@pytest.mark.parametrize("edit, field, message", [
    (lambda m: m.pop("camera"), "camera", "is missing"),
    (lambda m: m.pop("language"), "language", "is missing"),
    (lambda m: m["graphs"]["driving"].update(file=7), "graphs.driving.file", "expected a non-empty string, found 7"),
    (lambda m: m["graphs"]["decoder"].update(external_data=[None]), "graphs.decoder.external_data[0]",
     "expected a non-empty string"),
    (lambda m: m["graphs"]["driving"].pop("inputs"), "graphs.driving.inputs", "is missing"),
    (lambda m: m["graphs"]["driving"]["inputs"][0].update(shape="1x2"), "graphs.driving.inputs[0].shape",
     "expected a list"),
    (lambda m: m["graphs"]["driving"]["inputs"][0].update(dtype="complex128"), "graphs.driving.inputs[0].dtype",
     "expected one of"),
    (lambda m: m["model"]["config"]["preprocess"].update(crop_bottom_fraction="0.3"),
     "model.config.preprocess.crop_bottom_fraction", "expected a finite number in [0, 0.9]"),
    (lambda m: m["model"]["config"]["preprocess"].update(resize_hw=[56]), "model.config.preprocess.resize_hw",
     "expected a list of 2"),
    (lambda m: m["model"]["config"]["preprocess"].update(interpolation="lanczos"),
     "model.config.preprocess.interpolation", "expected one of"),
    (lambda m: m["model"]["config"]["preprocess"].update(std=[0.2, 0.0, 0.2]), "model.config.preprocess.std[1]",
     "expected a finite number in (0"),
    (lambda m: m["camera"].update(width=True), "camera.width", "expected an int in [2, 16385)"),
    (lambda m: m["language"].update(prompt_ids=[1, -1]), "language.prompt_ids[1]", "expected an int in [0, 151655)"),
    (lambda m: m["language"].update(stop_ids=[10**6]), "language.stop_ids[0]", "expected an int in [0, 151655)"),
    (lambda m: m["language"].update(max_new_tokens=10**9), "language.max_new_tokens", "expected an int in [0, 4097)"),
    (lambda m: m["graphs"]["decoder"].update(vocab_size="big"), "graphs.decoder.vocab_size", "expected an int >= 1"),
    (lambda m: m["files"].update({"x": "not-a-hash"}), "files['x']", "expected a lowercase hex sha256"),
    (lambda m: m.update(tokenizer=["tokenizer.json"]), "tokenizer", "expected a non-empty string"),
])
def test_a_malformed_manifest_is_a_schema_error_naming_the_field(bundle_copy, edit, field, message):
    manifest = read(bundle_copy)
    edit(manifest)
    write(bundle_copy, manifest)
    with pytest.raises(ManifestSchemaError) as caught:
        open_bundle(bundle_copy)
    assert caught.value.field == field
    assert f"manifest field {field!r}" in str(caught.value) and message in str(caught.value)


def test_deeply_nested_json_is_a_bundle_error_not_a_recursion_error(bundle_copy):
    manifest = json.dumps(read(bundle_copy))
    deep = "[" * 200_000 + "]" * 200_000
    (bundle_copy / "manifest.json").write_text(manifest[:-1] + f', "extra": {deep}}}')
    with pytest.raises(BundleError, match=r"manifest\.json nests too deeply to be a manifest"):
        open_bundle(bundle_copy)


# --- signatures ------------------------------------------------------------------------------------
def test_a_signed_bundle_opens_with_its_key_in_every_form(signed_bundle, keys):
    private, public, identity = keys
    assert open_bundle(signed_bundle, trusted_keys=public).signed_by == identity
    from cryptography.hazmat.primitives import serialization

    key = serialization.load_pem_public_key(public.read_bytes())
    raw = key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    other = ed25519.Ed25519PrivateKey.generate().public_key()
    for trusted in ([other, str(public)], key, raw):
        assert open_bundle(signed_bundle, trusted_keys=trusted).signed_by == identity
    runner = DrivingRunner(signed_bundle, warmup=0, trusted_keys=[public])
    assert runner.bundle.signed_by == identity
    assert LanguageRunner(runner.bundle, trusted_keys=public).bundle.signed_by == identity


def test_an_unsigned_bundle_is_refused_when_keys_are_given(bundle_copy, keys):
    with pytest.raises(SignatureError, match=r"unsigned \(no manifest\.sig\), and trusted keys .* refusing it"):
        DrivingRunner(bundle_copy, warmup=0, trusted_keys=[keys[1]])
    with pytest.raises(SignatureError, match="unsigned"):
        LanguageRunner(bundle_copy, trusted_keys=keys[1])
    with pytest.raises(SignatureError, match="unsigned"):
        LanguageRunner(open_bundle(bundle_copy), trusted_keys=keys[1])  # an opened Bundle is re-checked


def test_a_bundle_signed_by_another_key_is_refused(signed_bundle):
    stranger = ed25519.Ed25519PrivateKey.generate().public_key()
    with pytest.raises(SignatureError, match=r"does not verify with any trusted key .* signed by another key"):
        DrivingRunner(signed_bundle, warmup=0, trusted_keys=[stranger])


def test_a_consistently_rehashed_forgery_fails_the_signature(signed_bundle, keys):
    """Hashes and binding cannot stop someone who rewrites everything; the signature does."""
    manifest = read(signed_bundle)
    manifest["created"] = "2030-01-01T00:00:00Z"  # any byte of the manifest
    write(signed_bundle, manifest)
    with pytest.raises(SignatureError, match="manifest.json changed after signing"):
        open_bundle(signed_bundle, trusted_keys=keys[1])


def test_a_garbled_signature_file_is_a_signature_error(signed_bundle, keys):
    (signed_bundle / SIGNATURE_NAME).write_text('{"format": "rtvla-edge/signature", "algorithm": "ed25519", '
                                                '"signature": "***"}')
    with pytest.raises(SignatureError, match=r"manifest\.sig is not a readable signature"):
        open_bundle(signed_bundle, trusted_keys=keys[1])


@pytest.mark.parametrize("trusted, message", [
    ([], "expected at least one public key"),
    ([b"not a key"], "not an Ed25519 public key"),
    ([Path("/nonexistent.pub")], "cannot read it"),
    ([3], "expected a path, bytes or an Ed25519PublicKey"),
])
def test_bad_trusted_keys_are_signature_errors(signed_bundle, trusted, message):
    with pytest.raises(SignatureError, match=message):
        open_bundle(signed_bundle, trusted_keys=trusted)


def test_an_unsigned_bundle_still_opens_without_keys(bundle_copy):
    assert open_bundle(bundle_copy).signed_by is None


def test_the_runtime_needs_cryptography_only_for_keys(signed_bundle, keys):
    """With `cryptography` unimportable: opening without keys works, with keys it is a clear error."""
    code = (f"import sys; sys.modules['cryptography'] = None\n"
            f"from rtvla_edge.runtime import DrivingRunner\n"
            f"from rtvla_edge.core.errors import SignatureError\n"
            f"DrivingRunner({str(signed_bundle)!r}, warmup=0)\n"
            f"try:\n    DrivingRunner({str(signed_bundle)!r}, warmup=0, trusted_keys={str(keys[1])!r})\n"
            f"except SignatureError as e:\n    print(e)\n")
    repo = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         env={"PYTHONPATH": str(repo), "PATH": "/usr/bin:/bin"}).stdout
    assert "need the `cryptography` package, which is not installed (pip install \"rtvla-edge[sign]\")" in out


def test_export_sign_and_keygen_cli(tmp_path, tiny_ckpt):
    from click.testing import CliRunner

    from rtvla_edge.cli import main

    runner = CliRunner()
    result = runner.invoke(main, ["keygen", "-o", str(tmp_path / "k.key")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "k.key").stat().st_mode & 0o777 == 0o600
    result = runner.invoke(main, ["export", str(tiny_ckpt), "-o", str(tmp_path / "b"), "--samples", "1",
                                  "--sign", str(tmp_path / "k.key")])
    assert result.exit_code == 0, result.output
    assert open_bundle(tmp_path / "b", trusted_keys=tmp_path / "k.key.pub").signed_by is not None
    result = runner.invoke(main, ["export", str(tiny_ckpt), "-o", str(tmp_path / "c"), "--sign", str(tiny_ckpt)])
    assert result.exit_code == 1 and "expected an unencrypted Ed25519 private key in PEM" in result.output
    assert not (tmp_path / "c").exists()
    np.testing.assert_array_equal(sorted(p.name for p in tmp_path.iterdir()), ["b", "k.key", "k.key.pub"])


def test_both_runners_take_a_path_or_an_opened_bundle(tiny_bundle):
    bundle = open_bundle(tiny_bundle)
    assert DrivingRunner(bundle, warmup=0).bundle is bundle
    assert DrivingRunner(tiny_bundle, warmup=0).bundle.root == tiny_bundle
    assert LanguageRunner(bundle).bundle is bundle
    assert LanguageRunner(str(tiny_bundle)).bundle.root == tiny_bundle
    with pytest.raises(BundleError, match="expected a bundle directory or an opened Bundle, found int"):
        LanguageRunner(3)
