"""Click commands of the fleet jobs; registered in `rtvla_edge.cli` (import them through it).

`explain` keeps its one-log form (results printed, nothing written) and grows the fleet form:
several logs, or `--out`, or `--engine ray` write resumable JSON-lines results instead.
"""

from __future__ import annotations

import click

from rtvla_edge.cli import downgrade_option, emit, json_option, progress, providers_option, trusted_key_option
from rtvla_edge.errors import RtvlaError
from rtvla_edge.fleet.engine import ENGINES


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


def _frames_option(ctx, param, value):
    from rtvla_edge.explain import parse_frames

    try:
        return None if value is None else parse_frames(value)
    except RtvlaError as exc:
        raise click.BadParameter(str(exc)) from None


@click.command("explain")
@click.argument("log_dirs", metavar="LOG_DIR...", nargs=-1, required=True, type=click.Path())
@click.option("--bundle", required=True, type=click.Path(), help="The bundle that drove (or one to compare).")
@click.option("--frames", callback=_frames_option, metavar="IDS",
              help="Frame ids to explain in each log, as logged, e.g. 3,5,10-12 [default: every frame].")
@click.option("--max-tokens", type=click.IntRange(min=1), help="Tokens per commentary [default: the bundle's].")
@click.option("--out", type=click.Path(dir_okay=False),
              help="Results file (JSON lines); a rerun skips the frames it holds. Needed for several logs or Ray.")
@click.option("--retry-failed", is_flag=True, help="Run again the frames whose rows in --out record a failure.")
@engine_options
@providers_option
@downgrade_option
@trusted_key_option
@json_option
def explain_cmd(log_dirs, bundle, frames, max_tokens, out, retry_failed, engine, address, workers, threads,
                batch_size, providers, allow_downgrade, trusted_keys, as_json) -> None:
    """Explain logged frames offline: commentary from the language branch (paper Sec. 4.5).

    Re-runs the driving graph on each frame of a recorder dump to recover its visual tokens, then
    decodes greedily. Text needs a bundle with a tokenizer; token ids are always shown.
    `replay_error_m` is how far the re-computed path is from the logged one (0 for the same
    frame, bundle and provider).

    With --out, every frame's row (log content hash, frame, bundle manifest hash, tokens, text or
    its error) is appended to a JSON-lines file as it is done; a rerun does only the frames not in
    it. --engine ray spreads the frames over Ray actors, on this machine or a cluster (--address).

    \b
    rtvla-edge explain incident-log/ --bundle bundle
    rtvla-edge explain incident-log/ --bundle bundle --frames 120-140 --max-tokens 40 --json
    rtvla-edge explain fleet/*/ --bundle bundle --out results.jsonl
    rtvla-edge explain fleet/*/ --bundle bundle --out results.jsonl --engine ray --workers 8 --threads-per-worker 2
    """
    fleet_form = out is not None or len(log_dirs) > 1 or engine != "local" or retry_failed
    if not fleet_form:
        return _explain_one(log_dirs[0], bundle, frames, max_tokens, providers, allow_downgrade, trusted_keys, as_json)
    if out is None:
        raise click.UsageError("several LOG_DIRs, --engine ray or --retry-failed write resumable results: "
                               "give --out results.jsonl")
    from rtvla_edge.fleet.explain_logs import explain_logs

    summary = explain_logs(log_dirs, bundle, out, engine=engine_from(engine, address, workers, threads, batch_size),
                           frames=frames, max_new_tokens=max_tokens, providers=providers,
                           allow_downgrade=allow_downgrade, retry_failed=retry_failed, progress=progress,
                           trusted_keys=trusted_keys)
    emit(summary.to_json(), as_json,
         f"explain: {summary.done} done, {summary.skipped} skipped (already in {summary.results}), "
         f"{summary.failed} failed, in {summary.seconds:.1f} s ({summary.frames_per_s:.2f} frames/s, "
         f"{summary.engine} engine, {summary.workers} worker(s) x {summary.threads_per_worker} thread(s))"
         + (f"; cut a torn last line of {summary.repaired_bytes} bytes left by an interrupted run"
            if summary.repaired_bytes else ""))


def _explain_one(log_dir, bundle, frames, max_tokens, providers, allow_downgrade, trusted_keys, as_json) -> None:
    """The one-log form: explain and print, nothing written."""
    from rtvla_edge.explain import explain_log

    results = [r.to_json() for r in explain_log(log_dir, bundle, frames=frames, max_new_tokens=max_tokens,
                                                 providers=providers, allow_downgrade=allow_downgrade,
                                                 progress=progress, trusted_keys=trusted_keys)]
    lines = []
    for r in results:
        (x1, y1), (x2, y2) = r["target_points"]
        lines.append(f"frame {r['frame_id']}  t={r['timestamp']:.3f} s  {r['speed_mps']:.1f} m/s  "
                     f"target points ({x1:.1f}, {y1:.1f}) ({x2:.1f}, {y2:.1f}) m")
        if r["text"] is not None:
            lines.append(f"  {r['text']!r}")
        lines.append(f"  tokens ({len(r['tokens'])}): {r['tokens']}")
        per_token = f", {r['decode_ms_per_token']:.2f} ms/token" if r["decode_ms_per_token"] is not None else ""
        replay = f", replay error {r['replay_error_m']:.3g} m" if r["replay_error_m"] is not None else ""
        lines.append(f"  prefill {r['prefill_ms']:.1f} ms{per_token}{replay}")
    emit({"log": str(log_dir), "bundle": str(bundle), "frames": results}, as_json,
         "\n".join(lines) or f"{log_dir}: no frame to explain")


def run_teacher_targets(teacher, data_dir, out, student_profile, top_k, temperature, engine, as_json) -> None:
    """The body of `distill-data --teacher-targets` (its options live with the command in rtvla_edge.cli)."""
    from rtvla_edge.fleet.teacher_targets import teacher_targets

    if teacher is None or data_dir is None:
        raise click.UsageError("--teacher-targets needs --teacher T.pt and --data DIR")
    summary = teacher_targets(teacher, data_dir, out, student_profile, engine=engine, top_k=top_k,
                              temperature=temperature, progress=progress)
    emit(summary.to_json(), as_json,
         f"wrote {summary.directory}: teacher targets for {summary.samples} samples in {summary.seconds:.1f} s "
         f"({summary.engine} engine, {summary.workers} worker(s)); top {summary.top_k} logits keep "
         f"{summary.kept_mass['mean']:.4f} of the teacher's probability on average (min {summary.kept_mass['min']:.4f})")
