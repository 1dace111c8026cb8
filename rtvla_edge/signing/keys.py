"""Ed25519 key pairs and bundle signing (formats: rtvla_edge.runtime.signature's docstring)."""

from __future__ import annotations

import os
from pathlib import Path

from rtvla_edge.core.errors import SignatureError
from rtvla_edge.runtime.manifest import open_bundle
from rtvla_edge.runtime.signature import crypto_modules, key_id, load_private_key, sign_manifest


def generate_keypair(private_path: str | os.PathLike, public_path: str | os.PathLike | None = None, *,
                     force: bool = False) -> tuple[Path, Path, str]:
    """A new key pair: the private key as unencrypted PKCS#8 PEM, mode 0600 whatever the umask (it is
    a secret), the public key as PEM beside it (`<private>.pub` by default). -> (private, public, key id)."""
    ed25519, serialization, _ = crypto_modules()
    private_path = Path(private_path)
    public_path = Path(public_path) if public_path is not None else private_path.with_name(private_path.name + ".pub")
    for path in (private_path, public_path):
        if path.exists() and not force:
            raise SignatureError(f"key file {path}: exists; pass --force to replace it")
        if not path.parent.is_dir():
            raise SignatureError(f"key file {path}: its folder {path.parent} does not exist")
    key = ed25519.Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
    public_pem = key.public_key().public_bytes(serialization.Encoding.PEM,
                                               serialization.PublicFormat.SubjectPublicKeyInfo)
    _write(private_path, private_pem, 0o600)
    _write(public_path, public_pem, 0o666)  # less the umask, as any file
    return private_path, public_path, key_id(key.public_key())


def sign_bundle(bundle_dir: str | os.PathLike, private_key_path: str | os.PathLike) -> str:
    """Verify the bundle (hashes, binding), then write its manifest.sig; returns the key id."""
    key = load_private_key(private_key_path)
    bundle = open_bundle(bundle_dir)
    try:
        return sign_manifest(bundle.root, key)
    except OSError as exc:
        raise SignatureError(f"bundle {bundle.root}: cannot write its signature ({exc.strerror})") from None


def _write(path: Path, data: bytes, mode: int) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise SignatureError(f"key file {path}: could not be written ({exc.strerror})") from None
