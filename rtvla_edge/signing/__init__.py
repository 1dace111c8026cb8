"""Signing keys and signatures for bundles (the verifying side is `rtvla_edge.runtime.signature`,
which a vehicle image carries): `generate_keypair`, `sign_bundle` (the commands: rtvla_edge/cli/signing.py)."""

from rtvla_edge.signing.keys import generate_keypair, sign_bundle

__all__ = ["generate_keypair", "sign_bundle"]
