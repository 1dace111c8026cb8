"""`rtvla-edge keygen` and `rtvla-edge sign`: Ed25519 keys and signed bundles."""

from __future__ import annotations

import click

from rtvla_edge.cli.common import emit, force_option, json_option


@click.command("keygen")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Private key file to write (mode 0600); the public key goes to OUTPUT.pub.")
@force_option("existing key files")
@json_option
def keygen_cmd(output: str, force: bool, as_json: bool) -> None:
    """Make an Ed25519 key pair for signing bundles.

    Keep the private key off the vehicle; give runners the public one (trusted_keys).

    \b
    rtvla-edge keygen -o signing.key
    rtvla-edge export ckpt.pt -o bundle --sign signing.key
    """
    from rtvla_edge.signing.keys import generate_keypair

    private, public, identity = generate_keypair(output, force=force)
    result = {"private_key": str(private), "public_key": str(public), "key_id": identity}
    emit(result, as_json, f"wrote {private} (private, keep it secret) and {public} (public); key id {identity}")


@click.command("sign")
@click.argument("bundle", type=click.Path(file_okay=False))
@click.option("--key", "key_path", required=True, type=click.Path(dir_okay=False), help="Ed25519 private key file.")
def sign_cmd(bundle: str, key_path: str) -> None:
    """Sign an existing bundle (verified first): writes BUNDLE/manifest.sig.

    \b
    rtvla-edge sign bundle --key signing.key
    """
    from rtvla_edge.signing.keys import sign_bundle

    click.echo(f"signed {bundle} with key {sign_bundle(bundle, key_path)}")
