"""Signed bundles: an Ed25519 signature over the exact bytes of manifest.json, in `manifest.sig`.

The manifest lists the sha256 of every other file and each graph carries the manifest's digest
(`runtime.binding`), so one signature over the manifest's bytes covers the whole bundle: a runner
given `trusted_keys` verifies the signature first, then `open_bundle` checks every hash against the
signed manifest. Without trusted keys nothing here runs, and a signature present is ignored.

`manifest.sig` (JSON): {"format": "rtvla-edge/signature", "algorithm": "ed25519", "key_id": the
first 16 hex digits of the sha256 of the raw 32-byte public key, "signature": base64 of the 64-byte
signature}. The key id is only a hint for people; verification tries each trusted key.

Keys: private keys are unencrypted PKCS#8 PEM files (`rtvla-edge keygen`); public keys are PEM
SubjectPublicKeyInfo files, OpenSSH `ssh-ed25519` lines, 32 raw bytes, or `Ed25519PublicKey`s.
The `cryptography` package is imported only when keys are used, so a vehicle image that does not
verify signatures need not carry it (`pip install "rtvla-edge[sign]"` adds it).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
from pathlib import Path

from rtvla_edge.core.errors import SignatureError
from rtvla_edge.core.schema import Object, String
from rtvla_edge.core.untrusted import read_bounded, read_json

SIGNATURE_NAME = "manifest.sig"
SIGNATURE_FORMAT = "rtvla-edge/signature"
# A signature file is ~200 bytes and a PEM or OpenSSH key ~100: a file of more than 64 KiB is
# neither, and is refused before it is read (a trusted-key path may be a device that never ends).
MAX_SIGNATURE_BYTES = 64 << 10
MAX_KEY_BYTES = 64 << 10
SIGNATURE = Object({"format": String(choices=(SIGNATURE_FORMAT,)), "algorithm": String(choices=("ed25519",)),
                    "signature": String()}, {"key_id": String(allow_empty=True)}, extra=True)


def crypto_modules():
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ModuleNotFoundError:
        raise SignatureError("signed bundles need the `cryptography` package, which is not installed "
                             "(pip install \"rtvla-edge[sign]\")") from None
    return ed25519, serialization, InvalidSignature


def key_id(public_key) -> str:
    _, serialization, _ = crypto_modules()
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def load_public_keys(trusted_keys) -> list:
    """One key (a path, bytes or key object) or a sequence of them -> Ed25519PublicKey objects."""
    if isinstance(trusted_keys, (str, os.PathLike, bytes)) or hasattr(trusted_keys, "verify"):
        trusted_keys = [trusted_keys]
    try:
        keys = list(trusted_keys)
    except TypeError:
        raise SignatureError(f"trusted_keys: expected public keys (paths, bytes or Ed25519PublicKey), "
                             f"found {type(trusted_keys).__name__}") from None
    if not keys:
        raise SignatureError("trusted_keys: expected at least one public key, found none "
                             "(pass None to open a bundle without checking its signature)")
    return [_public_key(key) for key in keys]


def raw_public_keys(trusted_keys) -> tuple[bytes, ...]:
    """The keys as 32 raw bytes each: what a worker on another machine is handed, so that it checks
    the same keys the driver read, without a key file of its own."""
    _, serialization, _ = crypto_modules()
    return tuple(key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
                 for key in load_public_keys(trusted_keys))


def _public_key(key):
    ed25519, serialization, _ = crypto_modules()
    from cryptography.exceptions import UnsupportedAlgorithm  # present: crypto_modules checked
    if isinstance(key, ed25519.Ed25519PublicKey):
        return key
    where = "trusted key"
    if isinstance(key, (str, os.PathLike)):
        where = f"trusted key {key}"
        key = read_bounded(key, MAX_KEY_BYTES, label=where, error=SignatureError, kind="a public key")
    if not isinstance(key, bytes):
        raise SignatureError(f"{where}: expected a path, bytes or an Ed25519PublicKey, found {type(key).__name__}")
    try:
        if len(key) == 32:
            return ed25519.Ed25519PublicKey.from_public_bytes(key)
        loaded = (serialization.load_ssh_public_key(key) if key.startswith(b"ssh-")
                  else serialization.load_pem_public_key(key))
    except (ValueError, UnsupportedAlgorithm) as exc:  # the latter: a key type (OID) cryptography lacks
        raise SignatureError(f"{where}: not an Ed25519 public key in PEM, OpenSSH or raw form ({exc})") from None
    if not isinstance(loaded, ed25519.Ed25519PublicKey):
        raise SignatureError(f"{where}: expected an Ed25519 public key, found {type(loaded).__name__}")
    return loaded


def load_private_key(path: str | os.PathLike):
    ed25519, serialization, _ = crypto_modules()
    from cryptography.exceptions import UnsupportedAlgorithm  # present: crypto_modules checked
    data = read_bounded(path, MAX_KEY_BYTES, label=f"signing key {path}", error=SignatureError,
                        kind="an unencrypted Ed25519 private key in PEM (rtvla-edge keygen)")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError, UnsupportedAlgorithm) as exc:  # TypeError: the key is encrypted
        raise SignatureError(f"signing key {path}: expected an unencrypted Ed25519 private key in PEM "
                             f"(rtvla-edge keygen), could not load it ({exc})") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise SignatureError(f"signing key {path}: expected an Ed25519 private key, found {type(key).__name__}")
    return key


def sign_manifest(root: Path, private_key) -> str:
    """Write `root/manifest.sig` for the manifest.json now in `root`; returns the key id."""
    manifest_bytes = (root / "manifest.json").read_bytes()
    public_id = key_id(private_key.public_key())
    data = {"format": SIGNATURE_FORMAT, "algorithm": "ed25519", "key_id": public_id,
            "signature": base64.b64encode(private_key.sign(manifest_bytes)).decode("ascii")}
    tmp = root / (SIGNATURE_NAME + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, root / SIGNATURE_NAME)
    return public_id


def verify_signature(root: Path, manifest_bytes: bytes, trusted_keys) -> str:
    """The id of the trusted key whose signature `root/manifest.sig` holds over `manifest_bytes`."""
    keys = load_public_keys(trusted_keys)
    _, _, invalid_signature = crypto_modules()
    ids = [key_id(key) for key in keys]
    path = root / SIGNATURE_NAME
    if not path.is_file():
        raise SignatureError(f"bundle {root}: unsigned (no {SIGNATURE_NAME}), and trusted keys {ids} were "
                             f"given; refusing it")
    data = read_json(path, MAX_SIGNATURE_BYTES, label=f"bundle {root}: {SIGNATURE_NAME}", kind="a signature",
                     error=SignatureError, schema=SIGNATURE)
    try:
        signature = base64.b64decode(data["signature"], validate=True)
    except ValueError as exc:  # binascii.Error, or characters outside ASCII
        raise SignatureError(f"bundle {root}: {SIGNATURE_NAME} is not a readable signature ({exc})") from None
    for key, identity in zip(keys, ids):
        try:
            key.verify(signature, manifest_bytes)
            return identity
        except invalid_signature:
            continue
    raise SignatureError(
        f"bundle {root}: {SIGNATURE_NAME} does not verify with any trusted key {ids} (it names key "
        f"{data.get('key_id')!r}): signed by another key, or manifest.json changed after signing")
