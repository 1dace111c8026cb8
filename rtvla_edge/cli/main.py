"""The `rtvla-edge` group: every command registered here, errors turned into exit codes.

Adding a command: a function in the command family's module (`cli/<family>.py`) decorated with
`@click.command()`, whose first docstring line is the help summary; options from `cli.common`,
logic in a library module, output through `emit(result, as_json, text)`; then one line below.
`--debug` (before or after the command name) shows the traceback instead of the one-line message.
"""

from __future__ import annotations

import click

import rtvla_edge
from rtvla_edge.cli.bundles import export_cmd, quantize_cmd, validate_cmd
from rtvla_edge.cli.checkpoints import info_cmd, init_cmd, profiles_cmd
from rtvla_edge.cli.common import EXIT_ERROR, EXIT_PARITY, debug_option
from rtvla_edge.cli.demo import demo_cmd
from rtvla_edge.cli.distill import distill_cmd, distill_data_cmd
from rtvla_edge.cli.interchange import import_cmd
from rtvla_edge.cli.offline import drive_cmd, explain_cmd
from rtvla_edge.cli.profile import profile_cmd
from rtvla_edge.cli.signing import keygen_cmd, sign_cmd
from rtvla_edge.cli.vocab import vocab_group
from rtvla_edge.core.errors import ParityError, RtvlaError

COMMANDS = (init_cmd, profiles_cmd, info_cmd, export_cmd, validate_cmd, explain_cmd, drive_cmd, keygen_cmd,
            sign_cmd, quantize_cmd, vocab_group, demo_cmd, distill_cmd, distill_data_cmd, import_cmd, profile_cmd)


class _Main(click.Group):
    """Turns library errors into a clean message and an exit code (or a traceback under --debug).

    Every command also takes `--debug` itself, so it works after the command name as well as before.
    """

    def add_command(self, cmd: click.Command, name: str | None = None) -> None:
        debug_option(cmd)
        super().add_command(cmd, name)

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except RtvlaError as exc:
            if ctx.meta.get("rtvla_edge.debug"):
                raise
            click.echo(f"error: {exc}", err=True)
            ctx.exit(EXIT_PARITY if isinstance(exc, ParityError) else EXIT_ERROR)


@click.group(cls=_Main)
@debug_option
@click.version_option(rtvla_edge.__version__, prog_name="rtvla-edge")
def main() -> None:
    """Take a distilled RT-VLA driving model from a PyTorch checkpoint to a car.

    \b
    rtvla-edge profiles
    rtvla-edge init --profile rtvla-tiny -o ckpt.pt --seed 0
    rtvla-edge info ckpt.pt
    """


for command in COMMANDS:
    main.add_command(command)
