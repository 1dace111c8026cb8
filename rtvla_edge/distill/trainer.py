"""The distillation loop: stages in order, Adam per stage, periodic atomic checkpoints, resumption.

Every `checkpoint_every` steps and at the end of each stage the loop writes the training state
(`<ckpt>.state`: phi, the optimiser, stage and step) and then the student checkpoint itself
(`save_checkpoint`, metadata trained=True, stage, step), which `rtvla-edge export` reads directly.
Batches are a pure function of (seed, step) and nothing else in a step is random, so a run resumed
from a checkpoint continues exactly the loss trajectory the uninterrupted run would have followed.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch

from rtvla_edge.core.config import StudentConfig, TeacherConfig
from rtvla_edge.core.errors import CheckpointError, ConfigError, TeacherTargetsError
from rtvla_edge.distill.data import DataFolder, batch_indices, check_data, collate
from rtvla_edge.distill.projections import FeatureProjections
from rtvla_edge.distill.restrict import VocabRestriction
from rtvla_edge.distill.schedule import TrainOptions, set_trainable, stage_plan
from rtvla_edge.distill.state import check_matches, load_state, save_state, state_path
from rtvla_edge.distill.steps import STEP_LOSSES
from rtvla_edge.models.checkpoint import save_checkpoint

# Options a resumed stage must keep for its loss trajectory to continue unchanged.
TRAJECTORY_OPTIONS = ("lr", "batch", "seed", "rollout_tokens", "weights", "vocab_sha256")


@dataclass
class StepRecord:
    stage: str
    step: int  # steps done in the stage after this one
    loss: float
    terms: dict[str, float]
    seconds: float


@dataclass
class DistillResult:
    checkpoint: Path
    state: Path
    history: list[StepRecord]


def distill(student, teacher, data: Sequence[dict], output, stages: Sequence[str], options: TrainOptions, *,
            metadata: dict, resume: dict | None = None, vocab=None,
            progress: Callable[[str], None] | None = None) -> DistillResult:
    """Train `student` against the frozen `teacher` on `data` through `stages`, saving to `output`.

    `resume` is a training state (`state.load_state`) that `student`'s weights belong to: its stage
    continues from its step with its optimiser; a stage it finished, or one outside `stages`,
    means the run starts at the next stage (or the first of `stages`) with the weights as they are.
    `vocab` (a `rtvla_edge.vocab.Vocabulary`, whose hash `options.vocab_sha256` records) restricts
    the language stages to its ids.
    """
    output = Path(output)
    if (None if vocab is None else vocab.sha256) != options.vocab_sha256:
        raise ConfigError("distill: options.vocab_sha256 must be the hash of the vocabulary passed (or None without one)")
    restriction = None if vocab is None else VocabRestriction(vocab.ids, student.cfg.decoder.vocab_size, vocab.where)
    teacher.eval().requires_grad_(False)
    student.train()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(options.seed)
        projections = FeatureProjections(student.cfg, teacher.cfg)
    if resume is not None:
        projections.load_state_dict(resume["projections"])
    first, first_step, optimizer_state = _start(stages, options, resume)
    plain_options = dataclasses.asdict(options)
    history = []
    for stage in stages[first:]:
        student.zero_grad(set_to_none=True)
        optimizer = torch.optim.Adam(set_trainable(stage, student, projections), lr=options.lr)
        if optimizer_state is not None:
            optimizer.load_state_dict(optimizer_state)
        for step in range(first_step, options.steps):
            start = time.perf_counter()
            batch = collate([data[i] for i in batch_indices(step, options.batch, len(data), options.seed)])
            loss, terms = STEP_LOSSES[stage](student, teacher, projections, batch, options, vocab=restriction)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            done = step + 1
            record = StepRecord(stage, done, float(loss.detach()), {k: float(v) for k, v in terms.items()},
                                time.perf_counter() - start)
            history.append(record)
            if progress is not None and (done % options.log_every == 0 or done == options.steps):
                progress(_progress_line(record, options.steps))
            if done % options.checkpoint_every == 0 or done == options.steps:
                save_state(state_path(output), stage, done, projections, optimizer, plain_options)
                save_checkpoint(output, student, student.cfg, metadata={
                    **metadata, "trained": True, "stage": stage, "step": done, "distill": plain_options})
        first_step, optimizer_state = 0, None
    student.eval()
    return DistillResult(output, state_path(output), history)


def distill_files(teacher_path, student_profile: str, data_dir, output, stage: str, options: TrainOptions, *,
                  resume: bool = False, vocab_path=None, teacher_targets=None,
                  progress: Callable[[str], None] | None = None) -> DistillResult:
    """`rtvla-edge distill`: load and check the teacher, the data, the vocabulary (`vocab_path`)
    and (with `resume`) the run to continue, or start a seeded random student of
    `student_profile`; then `distill`.

    `teacher_targets`: a folder from `distill-data --teacher-targets`, read instead of running the
    teacher in stages 1 and 2; refused unless made by this teacher file, from this data folder,
    for this student's visual token count and at this run's KL temperature."""
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.models import init_random
    from rtvla_edge.models.checkpoint import load_checkpoint

    output = Path(output)
    if output.exists() and not resume:
        raise CheckpointError(f"checkpoint {output}: exists; pass --resume to continue its run, or choose a new path")
    profile = load_profile(student_profile)
    teacher = load_checkpoint(teacher_path)
    check_pair(profile.config, teacher.config, student_profile, teacher_path)
    data = DataFolder(data_dir)
    check_data(data, profile.config, teacher.config, str(data_dir))
    vocab = None
    if vocab_path is not None:
        from rtvla_edge.runtime.vocabulary import load_vocabulary

        vocab = load_vocabulary(vocab_path)
        vocab.check_within(profile.config.decoder.vocab_size, "student's decoder")
        vocab.check_keeps(profile.config.language.prompt_ids, profile.config.language.stop_ids)
        VocabRestriction(vocab.ids, profile.config.decoder.vocab_size, vocab.where).check_data(data, str(data_dir))
        options = dataclasses.replace(options, vocab_sha256=vocab.sha256)
    if teacher_targets is not None and vocab is not None:
        # Stored targets keep the teacher's top-k over the whole vocabulary with its log-sum-exp;
        # the restricted softmax --vocab trains on needs the log-sum-exp over the kept ids instead.
        raise TeacherTargetsError(f"--teacher-targets {teacher_targets} with --vocab {vocab_path}: the stored "
                                  "targets normalise over the full vocabulary, not the kept ids; train with one "
                                  "or the other")
    if teacher_targets is not None:
        data = with_teacher_targets(data, teacher_targets, teacher_path, data_dir, profile.config, options)
    state = None
    if resume:
        state = load_state(state_path(output))
        loaded = load_checkpoint(output)
        if loaded.config != profile.config:
            raise ConfigError(f"checkpoint {output} holds another architecture than --student-profile "
                              f"{student_profile!r}; resume with the profile it was trained from")
        check_matches(state, loaded.metadata, state_path(output), output)
        student = loaded.model
    else:
        student = init_random(profile.config, seed=options.seed)
    metadata = {"profile": profile.name, "profile_source": profile.source, "teacher": str(teacher_path),
                **({"teacher_targets": str(teacher_targets)} if teacher_targets is not None else {})}
    if vocab is not None:
        metadata["vocab"] = {"size": len(vocab), "ids_sha256": vocab.sha256, "file": str(vocab_path)}
    return distill(student, teacher.model, data, output, stage_plan(stage), options, metadata=metadata,
                   resume=state, vocab=vocab, progress=progress)


def with_teacher_targets(data: DataFolder, targets_dir, teacher_path, data_dir, student: StudentConfig,
                         options: TrainOptions):
    """`data` with each sample's stored teacher targets, once they are shown to belong to this run."""
    from rtvla_edge.core.paths import sha256_file
    from rtvla_edge.distill.targets import TeacherTargets, WithTargets, data_sha256

    targets = TeacherTargets(targets_dir)
    targets.check(teacher_sha256=sha256_file(Path(teacher_path)), data_sha256=data_sha256(data_dir),
                  student_tokens=visual_token_count(student), temperature=options.weights.temperature,
                  teacher=str(teacher_path), data=str(data_dir))
    return WithTargets(data, targets)


def visual_token_count(student: StudentConfig) -> int:
    """N_s: the student's visual tokens, one per patch (what L_vision pools V^T to)."""
    h, w = student.grid_hw
    return h * w


def check_pair(student, teacher, student_name, teacher_name) -> None:
    """The pair must be a student and a teacher sharing a vocabulary (the KL compares their logits)."""
    if not isinstance(student, StudentConfig):
        raise ConfigError(f"student {student_name}: expected a student architecture, found a {student.kind}")
    if not isinstance(teacher, TeacherConfig):
        raise ConfigError(f"teacher {teacher_name}: expected a teacher architecture, found a {teacher.kind}")
    if student.decoder.vocab_size != teacher.llm.vocab_size:
        raise ConfigError(f"student vocabulary {student.decoder.vocab_size} != teacher vocabulary "
                          f"{teacher.llm.vocab_size}: logit distillation needs a shared tokenizer")


def _start(stages: Sequence[str], options: TrainOptions, resume: dict | None) -> tuple[int, int, dict | None]:
    """(index of the first stage to run, its first step, the optimiser state to restore)."""
    if resume is None or resume["stage"] not in stages:
        return 0, 0, None
    index = list(stages).index(resume["stage"])
    if resume["step"] >= options.steps:
        return index + 1, 0, None
    now = dataclasses.asdict(options)
    changed = [k for k in TRAJECTORY_OPTIONS if resume["options"].get(k) != now[k]]
    if changed:
        raise ConfigError(
            f"resume: stage {resume['stage']} ran with " + ", ".join(f"{k}={resume['options'].get(k)!r}" for k in changed)
            + "; continue it with the same values (mid-stage, only --steps and the checkpoint and progress "
            "intervals may change)"
        )
    return index, resume["step"], resume["optimizer"]


def _progress_line(record: StepRecord, steps: int) -> str:
    terms = " ".join(f"{k} {v:.4g}" for k, v in record.terms.items())
    return f"stage {record.stage} step {record.step}/{steps}: loss {record.loss:.4g} ({terms}) {record.seconds:.2f} s/step"
