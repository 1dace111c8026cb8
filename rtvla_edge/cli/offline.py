"""`rtvla-edge drive` and `explain`: the runtime over recorded input, on a host (open loop, offline).

`explain` keeps its one-log form (results printed, nothing written) and has the fleet form:
several logs, or `--out`, or `--engine ray` write resumable JSON-lines results instead.
"""

from __future__ import annotations

import json

import click

from rtvla_edge.cli.common import (downgrade_option, emit, engine_from, engine_options, force_option, json_option,
                                   progress, providers_option, trusted_key_option)
from rtvla_edge.core.errors import RtvlaError


@click.command("drive")
@click.argument("input_path", metavar="INPUT", type=click.Path())
@click.option("--bundle", required=True, type=click.Path(), help="The bundle directory to drive with.")
@click.option("-o", "--out", type=click.Path(), help="Annotated video to write (mp4v).")
@click.option("--jsonl", type=click.Path(), help="Also write the per-frame records to this JSON-lines file.")
@click.option("--speed", default=5.0, show_default=True, type=float, help="Ego speed given with every frame, m/s.")
@click.option("--target-points", default="10,0,30,0", show_default=True, metavar="X1,Y1,X2,Y2",
              help="The two route target points, metres, ego frame (x forward, y right).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True),
              help="Frame rate of the annotated video [default: the input video's; 20 for a folder].")
@providers_option
@downgrade_option
@force_option("existing output files")
@click.option("--record", type=click.Path(file_okay=False), metavar="LOG_DIR",
              help="Also write a recorder dump for `rtvla-edge explain` (the model then sees each frame's JPEG).")
@click.option("--record-max-frames", default=2000, show_default=True, type=click.IntRange(1),
              help="The recorder's bound: a longer input keeps its last frames.")
@trusted_key_option
@json_option
def drive_cmd(input_path, bundle, out, jsonl, speed, target_points, fps, providers, allow_downgrade, force,
              record, record_max_frames, trusted_keys, as_json) -> None:
    """Drive a bundle over a video or a folder of frames (open loop): plans per frame, annotated video.

    Every frame gets the same ego speed and target points. One line per frame on stdout (JSON with
    --json); progress and the timing summary on stderr. Outputs appear only if the whole input ran.

    \b
    rtvla-edge drive run.mp4 --bundle bundle -o annotated.mp4
    rtvla-edge drive frames/ --bundle bundle --json --speed 8 > plans.jsonl
    rtvla-edge drive run.mp4 --bundle bundle --record incident-log/   # then: rtvla-edge explain incident-log/
    rtvla-edge drive run.mp4 --bundle bundle --trusted-key signing.pub   # only a bundle that key signed
    """
    from rtvla_edge.offline.drive import drive

    try:
        x1, y1, x2, y2 = (float(v) for v in target_points.split(","))
    except ValueError:
        raise click.BadParameter(f"expected X1,Y1,X2,Y2 in metres, found {target_points!r}",
                                 param_hint="--target-points") from None

    def show(record: dict) -> None:
        x, y = record["path"][-1]
        missed = "  DEADLINE MISSED" if record["deadline_missed"] else ""
        click.echo(json.dumps(record) if as_json else
                   f"{record['source']}: frame {record['frame_id']}, {record['latency_ms']:.1f} ms, "
                   f"path end ({x:.2f}, {y:.2f}) m{missed}")

    summary = drive(input_path, bundle, video=out, jsonl=jsonl, force=force, speed=speed,
                    target_points=((x1, y1), (x2, y2)), fps=fps, providers=providers,
                    allow_downgrade=allow_downgrade, on_frame=show, progress=progress, record=record,
                    record_max_frames=record_max_frames, trusted_keys=trusted_keys)
    latency = summary.latency_ms
    progress(f"drive: {summary.frames} frames in {summary.seconds:.1f} s on {', '.join(summary.providers)}; "
             f"latency p50 {latency['p50_ms']:.1f} / p99 {latency['p99_ms']:.1f} / max {latency['max_ms']:.1f} ms; "
             f"{summary.deadline_misses} over the {summary.deadline_ms:g} ms deadline"
             + "".join(f"; wrote {path}" for path in (summary.video, summary.jsonl, summary.log) if path)
             + (f" (its first {summary.log_dropped} frames dropped: --record-max-frames)" if summary.log_dropped else ""))


def _frames_option(ctx, param, value):
    from rtvla_edge.offline.explain import parse_frames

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
    from rtvla_edge.offline.explain import explain_log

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
