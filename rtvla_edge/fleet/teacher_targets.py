"""`rtvla-edge distill-data --teacher T.pt --data DIR --teacher-targets OUT`: the frozen teacher, once per sample.

    data folder --sample indices--> run_batches(TeacherTargetWorker) --targets--> TargetsWriter --> OUT

Each worker loads the teacher once (torch, `threads` intra-op threads = its Ray CPUs) and checks
the checkpoint it read is the one the driver hashed. The output is all or nothing: rows are
filled into a hidden folder as they come back, in any order, and it is renamed into place only
once every sample has its targets (`distill.targets.TargetsWriter`).
"""

from __future__ import annotations

import gc
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from rtvla_edge.core.errors import WorkerMismatchError
from rtvla_edge.fleet.engine import EngineOptions, run_batches

DEFAULT_TOP_K = 64


class TeacherTargetWorker:
    def __init__(self, *, teacher: str, teacher_sha256: str, data: str, student_tokens: int, top_k: int,
                 temperature: float, answer_length: int, threads: int = 1):
        import torch

        from rtvla_edge.core.paths import sha256_file
        from rtvla_edge.distill.data import DataFolder
        from rtvla_edge.models.checkpoint import load_checkpoint

        torch.set_num_threads(threads)
        found = sha256_file(Path(teacher))
        if found != teacher_sha256:
            raise WorkerMismatchError(f"worker on {socket.gethostname()}: teacher {teacher} has sha256 {found[:16]}..., "
                                      f"the driver's has {teacher_sha256[:16]}...; every node must see the same file")
        self.teacher = load_checkpoint(teacher).model.eval().requires_grad_(False)
        self.data = DataFolder(data)
        self.student_tokens, self.top_k, self.temperature = student_tokens, top_k, temperature
        self.answer_length = answer_length

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        from rtvla_edge.distill.data import collate
        from rtvla_edge.distill.targets import ANSWER_KEYS, compute_targets

        indices = [int(i) for i in batch["index"]]
        targets = compute_targets(self.teacher, collate([self.data[i] for i in indices]), self.student_tokens,
                                  self.top_k, self.temperature)
        for key in ANSWER_KEYS:  # one answer length for every batch: Ray stacks blocks of equal shapes
            pad = self.answer_length - targets[key].shape[1]
            targets[key] = np.pad(targets[key], [(0, 0), (0, pad)] + [(0, 0)] * (targets[key].ndim - 2))
        return {"index": np.asarray(indices, np.int64), **targets}


@dataclass(frozen=True)
class TargetsSummary:
    directory: str
    samples: int
    seconds: float
    top_k: int
    kept_mass: dict
    engine: str
    workers: int

    def to_json(self) -> dict:
        return dict(self.__dict__)


def teacher_targets(teacher_path, data_dir, out, student_profile: str, *, engine: EngineOptions = EngineOptions(),
                    top_k: int = DEFAULT_TOP_K, temperature: float = 1.0,
                    progress: Callable[[str], None] | None = None) -> TargetsSummary:
    """Run the teacher of `teacher_path` once on every sample of `data_dir`; write the targets to `out`."""
    from rtvla_edge.core.errors import ConfigError
    from rtvla_edge.core.paths import sha256_file
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.distill.data import DataFolder, check_data
    from rtvla_edge.distill.targets import TargetsWriter, data_sha256
    from rtvla_edge.distill.trainer import check_pair, visual_token_count
    from rtvla_edge.models.checkpoint import load_checkpoint

    engine.check()
    if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
        raise ConfigError(f"--top-k: expected an int >= 1, found {top_k!r}")
    if not temperature > 0:
        raise ConfigError(f"--temperature: expected a number > 0, found {temperature!r}")
    student = load_profile(student_profile).config
    loaded = load_checkpoint(teacher_path)
    teacher_config = loaded.config
    del loaded  # the workers load their own; a true-size teacher is GBs
    gc.collect()
    check_pair(student, teacher_config, student_profile, teacher_path)
    data = DataFolder(data_dir)
    check_data(data, student, teacher_config, str(data_dir))
    k = min(top_k, teacher_config.llm.vocab_size)
    meta = {"teacher_sha256": sha256_file(Path(teacher_path)), "data_sha256": data_sha256(data_dir),
            "student_visual_tokens": visual_token_count(student), "top_k": k, "temperature": float(temperature),
            "teacher": str(teacher_path), "data": str(data_dir)}
    answer_length = max(shard["commentary_ids"].shape[1] for shard in data.shards)
    worker_kwargs = {"teacher": str(teacher_path), "teacher_sha256": meta["teacher_sha256"], "data": str(data_dir),
                     "student_tokens": meta["student_visual_tokens"], "top_k": k, "temperature": float(temperature),
                     "answer_length": answer_length}
    start = time.perf_counter()
    writer = TargetsWriter(out, data, meta)
    try:
        done = 0
        for batch in run_batches([{"index": i} for i in range(len(data))], TeacherTargetWorker, worker_kwargs,
                                 engine, progress):
            writer.write(batch["index"], batch)
            done += len(batch["index"])
            if progress:
                progress(f"teacher targets: {done}/{len(data)} samples, "
                         f"{time.perf_counter() - start:.1f} s")
        path = writer.commit()
    except BaseException:
        writer.discard()
        raise
    return TargetsSummary(str(path), len(data), time.perf_counter() - start, k, writer.index["kept_mass"],
                          engine.engine, engine.workers)
