"""`rtvla-edge distill` and `rtvla-edge distill-data`: training a student, and the data it trains on.
torch and the trainer load inside the commands."""

from __future__ import annotations

import click

from rtvla_edge.cli.common import (data_option, emit, engine_from, engine_options, json_option, profile_option,
                                   progress, seed_option, teacher_targets_option, vocab_option)


@click.command("distill")
@click.option("--teacher", required=True, type=click.Path(dir_okay=False), help="The frozen teacher's checkpoint.")
@profile_option("--student-profile", default="rtvla-small",
                help="The student architecture (a new run starts from its seeded random init).")
@data_option("A data folder written by `rtvla-edge distill-data`.", required=True)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Student checkpoint to write; its training state goes to OUTPUT.state.")
@click.option("--stage", type=click.Choice(["1", "2", "onpolicy", "all"]), default="all", show_default=True,
              help="1: driving distillation, 2: language distillation, onpolicy: on-policy language fine-tuning.")
@click.option("--steps", default=1000, show_default=True, type=click.IntRange(1), help="Steps per stage.")
@click.option("--lr", default=1e-4, show_default=True, type=click.FloatRange(min=0, min_open=True))
@click.option("--batch", default=8, show_default=True, type=click.IntRange(1))
@click.option("--checkpoint-every", default=100, show_default=True, type=click.IntRange(1), help="Steps between checkpoints.")
@click.option("--rollout-tokens", type=click.IntRange(1), help="On-policy rollout length (default: the student's max_new_tokens).")
@click.option("--weight", "weights", multiple=True, metavar="NAME=VALUE",
              help="A loss weight or the KL temperature: gt, vision, query, waypoint, language_gt, kl, temperature.")
@seed_option("Student and projection init, batch order.")
@click.option("--resume", is_flag=True, help="Continue the run saved at OUTPUT (and OUTPUT.state).")
@vocab_option("Train the language stages over this vocabulary's ids only, as a bundle exported with it decodes.")
@teacher_targets_option("Stored teacher targets (`distill-data --teacher-targets`): stages 1 and 2 read them, no "
                        "teacher forward.")
@json_option
def distill_cmd(teacher, student_profile, data_dir, output, stage, steps, lr, batch, checkpoint_every, rollout_tokens,
                weights, seed, resume, vocab, teacher_targets, as_json) -> None:
    """Distil a student from a frozen teacher (driving, then language, then on-policy).

    Progress goes to stderr; the checkpoint is rewritten atomically every --checkpoint-every
    steps and at the end of each stage, and exports as it is.

    \b
    rtvla-edge distill-data --synthetic 64 -o data --student-profile rtvla-tiny --teacher-profile simlingo-tiny
    rtvla-edge init --profile simlingo-tiny -o teacher.pt
    rtvla-edge distill --teacher teacher.pt --student-profile rtvla-tiny --data data -o student.pt --steps 50
    rtvla-edge distill --teacher teacher.pt --student-profile rtvla-tiny --data data -o student.pt --steps 80 --resume
    """
    from rtvla_edge.distill.losses import parse_weights
    from rtvla_edge.distill.schedule import TrainOptions
    from rtvla_edge.distill.trainer import distill_files

    options = TrainOptions(steps=steps, lr=lr, batch=batch, checkpoint_every=checkpoint_every, seed=seed,
                           rollout_tokens=rollout_tokens, weights=parse_weights(weights))
    result = distill_files(teacher, student_profile, data_dir, output, stage, options, resume=resume, vocab_path=vocab,
                           teacher_targets=teacher_targets, progress=progress)
    last = {}
    for record in result.history:
        last[record.stage] = {"step": record.step, "loss": record.loss, **record.terms}
    data = {"checkpoint": str(result.checkpoint), "state": str(result.state), "steps_run": len(result.history),
            "seconds": round(sum(r.seconds for r in result.history), 2), "last": last}
    lines = [f"wrote {result.checkpoint} after {len(result.history)} step(s) in {data['seconds']} s"]
    lines += [f"  stage {name}: step {v['step']}, loss {v['loss']:.4g}" for name, v in last.items()]
    emit(data, as_json, "\n".join(lines))


@click.command("distill-data")
@click.option("--synthetic", "samples", type=click.IntRange(1), help="Number of synthetic samples to write.")
@click.option("-o", "--output", type=click.Path(file_okay=False), help="New data folder (with --synthetic).")
@profile_option("--student-profile", default="rtvla-small", help="The student architecture the data is for.")
@profile_option("--teacher-profile", default="simlingo", help="The teacher architecture the data is for.")
@seed_option("Seed of the synthetic samples.")
@click.option("--teacher", type=click.Path(dir_okay=False), help="With --teacher-targets: the frozen teacher's checkpoint.")
@data_option("With --teacher-targets: the data folder.")
@teacher_targets_option("Run the teacher once per sample of --data and store its targets in this new folder.")
@click.option("--top-k", default=64, show_default=True, type=click.IntRange(1),
              help="Teacher logits kept per answer token (with their log-sum-exp); >= the vocabulary keeps whole rows.")
@click.option("--temperature", default=1.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="The KL temperature the targets are for (`distill --weight temperature=...`).")
@engine_options
@json_option
def distill_data_cmd(samples, output, student_profile, teacher_profile, seed, teacher, data_dir, teacher_targets, top_k,
                     temperature, engine, address, workers, threads, batch_size, as_json) -> None:
    """Write a synthetic distillation data folder, or the teacher's targets for one.

    --synthetic N -o DIR: frames, ego state, waypoints, commentary; images stored at the student's
    and the teacher's input sizes, so the folder fits that pair. --teacher T.pt --data DIR
    --teacher-targets OUT: the frozen teacher run once per sample (here or on Ray), stored for
    `distill --teacher-targets OUT`.

    \b
    rtvla-edge distill-data --synthetic 64 -o data --student-profile rtvla-tiny --teacher-profile simlingo-tiny
    rtvla-edge distill-data --teacher teacher.pt --data data --teacher-targets targets --student-profile rtvla-tiny
    rtvla-edge distill-data --teacher teacher.pt --data data --teacher-targets targets --engine ray --workers 4
    """
    if teacher_targets is not None:
        if samples is not None or output is not None:
            raise click.UsageError("--teacher-targets works on an existing --data folder; --synthetic/-o make one")
        return run_teacher_targets(teacher, data_dir, teacher_targets, student_profile, top_k, temperature,
                                   engine_from(engine, address, workers, threads, batch_size), as_json)
    if samples is None or output is None:
        raise click.UsageError("give --synthetic N -o DIR (a data folder) or --teacher, --data and --teacher-targets")
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.distill.data import SyntheticData, write_folder
    from rtvla_edge.distill.trainer import check_pair

    student, teacher_cfg = load_profile(student_profile), load_profile(teacher_profile)
    check_pair(student.config, teacher_cfg.config, student_profile, teacher_profile)
    data = SyntheticData(samples, student.config, teacher_cfg.config, seed=seed)
    path = write_folder(output, data, source=f"synthetic seed {seed} for {student.name} / {teacher_cfg.name}")
    result = {"data": str(path), "samples": samples, "student_hw": list(student.config.preprocess.resize_hw),
              "teacher_hw": list(teacher_cfg.config.preprocess.resize_hw)}
    emit(result, as_json, f"wrote {path}: {samples} synthetic samples for {student.name} / {teacher_cfg.name}")


def run_teacher_targets(teacher, data_dir, out, student_profile, top_k, temperature, engine, as_json) -> None:
    """The body of `distill-data --teacher-targets`."""
    from rtvla_edge.fleet.teacher_targets import teacher_targets

    if teacher is None or data_dir is None:
        raise click.UsageError("--teacher-targets needs --teacher T.pt and --data DIR")
    summary = teacher_targets(teacher, data_dir, out, student_profile, engine=engine, top_k=top_k,
                              temperature=temperature, progress=progress)
    emit(summary.to_json(), as_json,
         f"wrote {summary.directory}: teacher targets for {summary.samples} samples in {summary.seconds:.1f} s "
         f"({summary.engine} engine, {summary.workers} worker(s)); top {summary.top_k} logits keep "
         f"{summary.kept_mass['mean']:.4f} of the teacher's probability on average (min {summary.kept_mass['min']:.4f})")
