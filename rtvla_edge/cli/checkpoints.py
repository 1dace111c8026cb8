"""`rtvla-edge init`, `profiles`, `info`: checkpoints and the architectures they hold."""

from __future__ import annotations

import click

from rtvla_edge.cli.common import (ARCHITECTURE_HELP, emit, force_option, json_option, profile_option, seed_option,
                                   table)


@click.command("init")
@profile_option(required=True)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Checkpoint file to write.")
@seed_option("Seed for the random initialisation (0 to 2**64 - 1, what torch.manual_seed takes).")
@force_option("an existing output file")
@json_option
def init_cmd(profile: str, output: str, seed: int, force: bool, as_json: bool) -> None:
    """Write a seeded, randomly initialised (untrained) checkpoint of a profile.

    \b
    rtvla-edge init --profile rtvla-tiny -o tiny.pt --seed 0
    rtvla-edge init --profile my-student.toml -o student.pt --force
    """
    from rtvla_edge.models.checkpoint import init_checkpoint
    from rtvla_edge.models.stats import count_parameters

    loaded = init_checkpoint(profile, output, seed=seed, force=force)
    params = count_parameters(loaded.model)
    result = {"path": str(loaded.path), "profile": loaded.metadata["profile"], "kind": loaded.config.kind,
              "parameters": params, "seed": seed, "trained": False}
    emit(result, as_json, f"wrote {loaded.path}: {result['profile']} ({result['kind']}), "
                          f"{params / 1e6:.2f}M parameters, seed {seed}, random init (untrained)")


@click.command("profiles")
@json_option
def profiles_cmd(as_json: bool) -> None:
    """List the built-in model profiles with their size and cost.

    Parameters and GFLOPs are computed from the architecture (meta device, no weights): driving
    GFLOPs per camera frame at batch 1, decode GFLOPs per generated token.

    \b
    rtvla-edge profiles
    rtvla-edge profiles --json
    """
    from rtvla_edge.models.stats import profile_summaries

    rows = profile_summaries()
    emit(rows, as_json, table(
        ["name", "kind", "params (M)", "driving GFLOPs/frame", "decode GFLOPs/token", "description"],
        [[r["name"], r["kind"], f"{r['parameters'] / 1e6:.1f}", f"{r['driving_gflops']:.3f}",
          f"{r['decode_gflops']:.3f}", r["description"]] for r in rows],
        right={2, 3, 4},
    ))


@click.command("info")
@click.argument("checkpoint", type=click.Path(dir_okay=False))
@profile_option(help=ARCHITECTURE_HELP)
@json_option
def info_cmd(checkpoint: str, profile: str | None, as_json: bool) -> None:
    """Show a checkpoint's architecture, metadata and parameter count.

    \b
    rtvla-edge info ckpt.pt
    rtvla-edge info lightning.ckpt --profile rtvla-small --json
    """
    from rtvla_edge.interchange import provenance_lines
    from rtvla_edge.models.checkpoint import load_checkpoint
    from rtvla_edge.models.stats import describe

    info = describe(load_checkpoint(checkpoint, profile=profile))
    lines = [f"{info['path']}: {info['kind']} ({info['source_format']} format), "
             f"{info['parameters'] / 1e6:.2f}M parameters ({info['parameters']:,})"]
    lines += [f"  {k:<10} {v}" for k, v in info["architecture"].items()]
    lines.append("metadata:")
    plain = {k: v for k, v in info["metadata"].items() if k not in ("import", "import_history")}
    lines += [f"  {k:<20} {v}" for k, v in plain.items()] or ["  (none)"]
    if "import" in info["metadata"]:
        lines += provenance_lines(info["metadata"])
    lines.append(f"tokenizer: {'included' if info['tokenizer'] else 'none'}")
    emit(info, as_json, "\n".join(lines))
