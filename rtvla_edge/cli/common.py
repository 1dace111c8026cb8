"""What every command shares: exit codes, output, and each option spelled once.

Conventions (house-style.md): results to stdout (`emit`), progress and warnings to stderr
(`progress`), `--json` for machines. Exit codes: EXIT_OK 0, EXIT_ERROR 1 (any `RtvlaError`,
printed as "error: ..."), EXIT_USAGE 2 (click usage errors), EXIT_PARITY 3 (ran, but parity or a
gate failed: `ParityError`). Options whose help differs by command are factories taking the help;
their flag, type and metavar are written here only. Imports no command module.
"""

from __future__ import annotations

import json

import click

from rtvla_edge.fleet.engine import ENGINES
from rtvla_edge.quantize.precision import CHOICES, INT8_WEIGHTS

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_PARITY = 3

# Kept in step with rtvla_edge.exporters.manifest.OPSETS (a test checks), without importing the torch side here.
EXPORT_OPSETS = (18, 19, 20, 21, 22, 23)
SEED_RANGE = click.IntRange(0, 2**64 - 1)  # what torch.manual_seed takes


# --- output ----------------------------------------------------------------------------------------
def emit(result, as_json: bool, text: str) -> None:
    """The command's result on stdout: `result` as JSON, or `text` for people."""
    click.echo(json.dumps(result, indent=2) if as_json else text)


def progress(message: str) -> None:
    """Progress and warnings go to stderr, so stdout stays the result."""
    click.echo(message, err=True)


def table(header: list[str], rows: list[list[str]], right: set[int] = frozenset()) -> str:
    """Columns padded to their widest cell; `right`: the indices of right-aligned columns."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def fmt(row):
        cells = [str(c).rjust(w) if i in right else str(c).ljust(w) for i, (c, w) in enumerate(zip(row, widths))]
        return "  ".join(cells).rstrip()

    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *map(fmt, rows)])


def file_sizes(bundle, files) -> list[str]:
    """One line per bundle file with its size, as export and quantize print them."""
    return [f"  {name:<24} {(bundle / name).stat().st_size / 1e6:9.2f} MB" for name in files]


# --- options every command may take ----------------------------------------------------------------
def _set_debug(ctx: click.Context, param, value: bool) -> None:
    if value:
        ctx.meta["rtvla_edge.debug"] = True  # ctx.meta is shared by the group and its commands


def debug_option(f):
    return click.option("--debug", is_flag=True, expose_value=False, is_eager=True, callback=_set_debug,
                        help="Show the full traceback on errors.")(f)


json_option = click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")


def force_option(what: str):
    return click.option("--force", is_flag=True, help=f"Replace {what}.")


def seed_option(help: str | None = None):
    return click.option("--seed", default=0, show_default=True, type=SEED_RANGE, help=help)


# --- models, checkpoints, inputs -------------------------------------------------------------------
def profile_option(flag: str = "--profile", *, required: bool = False, default: str | None = None,
                   help: str | None = None):
    # click (8.2+) reads an explicit default=None as a default, which would satisfy required=True.
    defaults = {} if default is None else {"default": default, "show_default": True}
    return click.option(flag, required=required, metavar="NAME_OR_TOML", **defaults,
                        help=help or "A built-in model profile (see `rtvla-edge profiles`) or a profile .toml file.")


ARCHITECTURE_HELP = "Architecture of a Lightning checkpoint or bare state dict (built-in name or .toml)."


def ckpt_option(help: str, required: bool = True):
    return click.option("--ckpt", "checkpoint", required=required, type=click.Path(dir_okay=False), help=help)


def samples_option(help: str):
    return click.option("--samples", default=4, show_default=True, type=click.IntRange(1, 256), help=help)


def images_option(help: str):
    return click.option("--images", type=click.Path(file_okay=False), help=help)


def tokenizer_option(help: str, required: bool = False):
    return click.option("--tokenizer", required=required, type=click.Path(dir_okay=False), help=help)


def vocab_option(help: str):
    return click.option("--vocab", type=click.Path(dir_okay=False), help=help)


def data_option(help: str, required: bool = False):
    return click.option("--data", "data_dir", required=required, type=click.Path(file_okay=False), help=help)


def teacher_targets_option(help: str):
    return click.option("--teacher-targets", type=click.Path(file_okay=False), metavar="OUT", help=help)


# --- running bundles -------------------------------------------------------------------------------
trusted_key_option = click.option(
    "--trusted-key", "trusted_keys", multiple=True, type=click.Path(dir_okay=False),
    callback=lambda ctx, param, value: list(value) or None,  # None: the signature is not checked
    help="Require a signature by this Ed25519 public key (repeatable); an unsigned bundle is refused.")

providers_option = click.option(
    "--providers", default="cpu", show_default=True,
    callback=lambda ctx, param, value: tuple(name.strip() for name in value.split(",") if name.strip()),
    help="Providers in priority order, comma-separated: cpu, cuda, tensorrt (onnxruntime's), or openvino "
         "(the OpenVINO runtime, extra [openvino]; only cpu may follow it).")

downgrade_option = click.option(
    "--allow-downgrade", is_flag=True, help="Run on the next provider when a requested one does not load (logged).")


# --- reduced precision (export --precision, quantize, validate) ------------------------------------
def _check_precision_choice(ctx, param, value: str) -> str:
    if value not in CHOICES:  # a usage error (exit 2), as click.Choice would give, with the ladder named
        raise click.BadParameter(f"unknown precision {value!r}: expected one of {', '.join(CHOICES)}",
                                 param_hint="--precision")
    return value


precision_option = click.option(
    "--precision", default="fp32", show_default=True, metavar="|".join(CHOICES), callback=_check_precision_choice,
    help="Per-graph precision ladder: fp32, fp16 (GPU targets), int8, int4, or auto (measure here, keep the "
         "fastest per graph that passes --max-path-error / --min-token-agreement).")


text_option = click.option(
    "--text", type=click.Path(dir_okay=False), metavar="FILE",
    help="Held-out UTF-8 text the language gates are measured on, teacher-forced over every position "
         "[default: the shipped rtvla_edge/texts/held-out.txt].")


def trained_judge_option(help: str):
    return click.option("--no-trained-judge", "trained_judge", is_flag=True, flag_value=False, default=True, help=help)


def quantize_options(command):
    """The options `export --precision` and `quantize` share, in the order --help shows them."""
    for option in reversed([
        click.option("--calibrate-images", type=click.Path(file_okay=False),
                     help="Folder of camera frames to calibrate the int8 driving graph on [default: seeded synthetic "
                          "scenes]; fewer readable frames than --calibration-samples is an error."),
        click.option("--calibration-samples", default=32, show_default=True, type=click.IntRange(1, 4096),
                     help="Frames the int8 driving graph is calibrated on."),
        click.option("--int8-weights", type=click.Choice(INT8_WEIGHTS), default="auto", show_default=True,
                     help="The int8 driving graph's weights: auto (7 bits where this CPU's int8 kernels would saturate "
                          "8 bits: AVX2 without VNNI), 7bit (runs exactly on any x86 CPU, for a mixed fleet) or 8bit "
                          "(VNNI/AMX CPUs only; refused where it would saturate)."),
        click.option("--target", default="cpu", show_default=True, metavar="TARGET",
                     help="Where the bundle will run (cpu, cuda, tensorrt, openvino, openvino-bf16 or a target .toml): "
                          "fp16 needs a GPU target; on an OpenVINO target the gates run there too and the manifest "
                          "records them (the runtime refuses OpenVINO at a precision hint the bundle was not gated at)."),
        click.option("--max-path-error", type=click.FloatRange(min=0, min_open=True), metavar="METRES",
                     help="auto: the largest path-waypoint error (max over samples) a graph may add, in metres."),
        click.option("--min-token-agreement", type=click.FloatRange(0, 1), metavar="F",
                     help="auto: the least greedy-token agreement with fp32 the decoder must keep (0..1) [default: "
                          "the profile's gate for each precision]."),
        text_option,
        trained_judge_option("Skip the SmolLM2-135M trained-decoder judge of the language recipe (recorded as skipped)."),
    ]):
        command = option(command)
    return command


# --- fleet jobs ------------------------------------------------------------------------------------
def engine_options(func):
    """--engine, --address, --workers, --threads-per-worker, --batch-size: shared by the fleet jobs."""
    for option in reversed([
        click.option("--engine", type=click.Choice(ENGINES), default="local", show_default=True,
                     help="local: in this process, no Ray needed. ray: a Ray Data actor pool (pip install "
                          "\"rtvla-edge[fleet]\")."),
        click.option("--address", metavar="auto|HOST:PORT",
                     help="Ray cluster to join (`ray start --head` prints it) [default: start Ray on this machine]."),
        click.option("--workers", default=1, show_default=True, type=click.IntRange(1),
                     help="Ray actors, each opening the models once."),
        click.option("--threads-per-worker", "threads", default=1, show_default=True, type=click.IntRange(1),
                     help="Intra-op threads per worker, also the CPUs each Ray actor reserves."),
        click.option("--batch-size", default=4, show_default=True, type=click.IntRange(1),
                     help="Items per worker call (the unit Ray retries when a worker dies)."),
    ]):
        func = option(func)
    return func


def engine_from(engine, address, workers, threads, batch_size):
    from rtvla_edge.fleet.engine import EngineOptions

    return EngineOptions(engine=engine, address=address, workers=workers, threads=threads, batch_size=batch_size)
