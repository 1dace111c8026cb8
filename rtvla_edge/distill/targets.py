"""Teacher targets: what the frozen teacher contributes to the losses, computed once per sample and stored.

The teacher's forward is most of a distillation step, and stages 1 and 2 run the same frozen teacher
on the same samples every epoch. Its outputs there depend on the sample alone, so they are computed
once (`rtvla-edge distill-data --teacher-targets`, on any engine) and read back by
`rtvla-edge distill --teacher-targets`. On-policy fine-tuning cannot use them: there the teacher
scores the student's own rollouts, which change every step.

What is stored, per sample (exactly what `losses.driving_loss` and `losses.language_loss` read):

    teacher_path             (Hp_t, 2) f32    waypoint heads' path
    teacher_speed_waypoints  (Hw_t, 2) f32    speed waypoints
    teacher_visual           (Ns, Dt)  f32    V^T already pooled to the student's Ns tokens
                                              (pooling to Ns again in L_vision is then the identity)
    teacher_queries          (30, Dt)  f32    Q^T
    teacher_answer_ids       (T, k)    int32  per answer token: the ids of the teacher's k largest logits
    teacher_answer_logits    (T, k)    f32    those logits, Z^T
    teacher_answer_lse       (T,)      f32    logsumexp(Z^T / tau) over the whole vocabulary row

so log P^T(v) = Z^T_v / tau - lse is exact for every kept id, and the KL summed over the kept ids
(`losses.sparse_kl_loss`) is exact term by term; it leaves out only the teacher's mass beyond the
top k, which the index reports (`kept_mass`). With k >= the vocabulary the row is stored whole and
the KL is the full one. The temperature is fixed when the targets are made (the lse depends on it).

Folder format (the shard layout of the data folder they belong to, one shard per data shard):

    OUT/index.json   {"format": "rtvla-edge/teacher-targets", "format_version": 1,
                      "teacher_sha256", "data_sha256", "samples", "student_visual_tokens",
                      "top_k", "temperature", "kept_mass": {"mean", "min"},
                      "shards": [{"dir": "shard-00000", "samples": n, "answer_length": T}, ...]}
    OUT/shard-00000/teacher_path.npy (n, Hp_t, 2) ... teacher_answer_lse.npy (n, T)

`data_sha256` hashes the data folder's index and every shard file, and `teacher_sha256` the teacher
checkpoint file: targets from another teacher or other data are refused, not mixed in.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from rtvla_edge.core.errors import TeacherTargetsError
from rtvla_edge.core.schema import Int, List, Number, Object, String, check
from rtvla_edge.core.untrusted import read_json
from rtvla_edge.distill.data import INDEX_NAME, MAX_INDEX_BYTES, DataFolder, check_shards, read_index
from rtvla_edge.distill.features import DrivingFeatures, teacher_driving_features, teacher_text_states
from rtvla_edge.distill.losses import pool_sequence, sparse_kl_loss

FORMAT = "rtvla-edge/teacher-targets"
FORMAT_VERSION = 1
ANSWER_KEYS = ("teacher_answer_ids", "teacher_answer_logits", "teacher_answer_lse")  # indexed by answer token
KEYS = ("teacher_path", "teacher_speed_waypoints", "teacher_visual", "teacher_queries", *ANSWER_KEYS)
DTYPES = {"teacher_answer_ids": np.int32}  # every other key float32
INDEX = Object({"teacher_sha256": String(), "data_sha256": String(), "samples": Int(0),
                "student_visual_tokens": Int(1), "top_k": Int(1), "temperature": Number(0.0, open_low=True),
                "kept_mass": Object({"mean": Number(), "min": Number()}, extra=True),
                "shards": List(Object({"dir": String(), "samples": Int(0), "answer_length": Int(0)}, extra=True))},
               extra=True)


# --- identities ----------------------------------------------------------------------------------
def data_sha256(directory: str | os.PathLike) -> str:
    """sha256 over a data folder's index.json and each shard's files (names and bytes, in order)."""
    root = Path(directory)
    raw, index = read_index(root)
    digest = hashlib.sha256(raw)
    for shard in index["shards"]:
        for path in sorted((root / shard["dir"]).glob("*.npy")):
            digest.update(f"{shard['dir']}/{path.name}\0".encode())
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    digest.update(block)
    return digest.hexdigest()


# --- computing (torch; one collated batch at a time) ---------------------------------------------
@torch.no_grad()
def compute_targets(teacher, batch: dict[str, torch.Tensor], student_tokens: int, top_k: int,
                    temperature: float) -> dict[str, np.ndarray]:
    """The teacher's targets for a collated batch (`data.collate`); answer arrays (B, T_batch, k).

    Each sample's targets are those of SimLingo's own prompt for it: the teacher's speed text pads
    its integer part to the fastest sample of a batch ("Current speed: 05.2 m/s." beside a 12 m/s
    sample), which would make a sample's targets depend on its batch-mates. So the batch runs in
    groups of equal speed-digit count, each reading exactly as a batch of one.
    """
    parts = [(rows, _targets(teacher, {k: v[rows] for k, v in batch.items()}, student_tokens, top_k, temperature))
             for rows in _speed_digit_groups(batch["speed"])]
    merged = {}
    for key, first in parts[0][1].items():
        merged[key] = np.zeros((len(batch["speed"]), *first.shape[1:]), first.dtype)
        for rows, values in parts:
            merged[key][rows.numpy()] = values[key]
    return merged


def _speed_digit_groups(speed: torch.Tensor) -> list[torch.Tensor]:
    """Row indices grouped by the integer digits of each speed's one-decimal text (as `speed_text_ids`)."""
    digits = torch.tensor([len(str(int(round(float(v) * 10)) // 10)) for v in speed.reshape(-1)])
    return [torch.nonzero(digits == d)[:, 0] for d in torch.unique(digits)]


def _targets(teacher, batch, student_tokens: int, top_k: int, temperature: float) -> dict[str, np.ndarray]:
    driving = teacher_driving_features(teacher, batch["teacher_image"], batch["speed"], batch["target_points"])
    text = teacher_text_states(teacher, batch["teacher_image"], batch["speed"], batch["target_points"],
                               batch["commentary_ids"], batch["commentary_mask"])
    size, answer_length = batch["commentary_ids"].shape
    k = min(top_k, teacher.cfg.llm.vocab_size)
    ids = np.zeros((size, answer_length, k), np.int32)
    logits = np.zeros((size, answer_length, k), np.float32)
    lse = np.zeros((size, answer_length), np.float32)
    for row in range(size):
        positions = text.target_mask[row].nonzero()[:, 0]  # teacher positions predicting answer tokens 0..n-1
        z = text.logits_at(torch.full_like(positions, row), positions)  # (n, V)
        kept = z.topk(k, dim=-1)
        n = len(positions)
        ids[row, :n], logits[row, :n] = kept.indices.numpy(), kept.values.numpy()
        lse[row, :n] = torch.logsumexp(z / temperature, dim=-1).numpy()
    return {"teacher_path": driving.path.numpy(), "teacher_speed_waypoints": driving.speed_waypoints.numpy(),
            "teacher_visual": pool_sequence(driving.visual, student_tokens).numpy(),
            "teacher_queries": driving.queries.numpy(),
            "teacher_answer_ids": ids, "teacher_answer_logits": logits, "teacher_answer_lse": lse}


# --- writing --------------------------------------------------------------------------------------
class TargetsWriter:
    """Rows arrive in any order (Ray); each shard's arrays are preallocated .npy memory maps in a
    hidden sibling directory, filled in place, and the folder is renamed into place at `commit`."""

    def __init__(self, directory, data: DataFolder, meta: dict):
        self.directory = Path(directory)
        if self.directory.exists() and (not self.directory.is_dir() or any(self.directory.iterdir())):
            raise TeacherTargetsError(f"teacher targets {self.directory}: expected a new or empty directory")
        if not self.directory.parent.is_dir():
            raise TeacherTargetsError(f"teacher targets {self.directory}: parent {self.directory.parent} does not exist")
        self.meta, self.data = meta, data
        self.staging = Path(tempfile.mkdtemp(prefix=f".{self.directory.name}.", dir=self.directory.parent))
        self.shards, self.arrays = [], []
        self.filled = np.zeros(len(data), bool)
        self.index: dict | None = None  # what commit wrote

    def write(self, indices: Sequence[int], values: dict[str, np.ndarray]) -> None:
        if not self.arrays:
            self._allocate(values)
        for row, index in enumerate(indices):
            shard = int(np.searchsorted(self.data.starts, index, side="right")) - 1
            offset = int(index) - int(self.data.starts[shard])
            for key in KEYS:
                target = self.arrays[shard][key]
                target[offset] = values[key][row][:target.shape[1]] if key in ANSWER_KEYS else values[key][row]
            self.filled[index] = True

    def _allocate(self, first: dict[str, np.ndarray]) -> None:
        """One .npy per key and data shard, shaped like the first batch (answer arrays: the shard's length)."""
        for number, shard_data in enumerate(self.data.shards):
            n, answer_length = shard_data["commentary_ids"].shape
            folder = self.staging / f"shard-{number:05d}"
            folder.mkdir()
            arrays = {}
            for key in KEYS:
                tail = first[key].shape[2:] if key in ANSWER_KEYS else first[key].shape[1:]
                shape = (n, answer_length, *tail) if key in ANSWER_KEYS else (n, *tail)
                arrays[key] = np.lib.format.open_memmap(folder / f"{key}.npy", mode="w+",
                                                        dtype=DTYPES.get(key, np.float32), shape=shape)
            self.shards.append({"dir": folder.name, "samples": n, "answer_length": answer_length})
            self.arrays.append(arrays)

    def commit(self) -> Path:
        if not self.filled.all():
            missing = np.flatnonzero(~self.filled)
            raise TeacherTargetsError(f"teacher targets: {len(missing)} sample(s) came back without targets "
                                      f"(first {missing[:5].tolist()}); nothing was written")
        masses = []
        for arrays, shard_data in zip(self.arrays, self.data.shards):
            logp = arrays["teacher_answer_logits"] / self.meta["temperature"] - arrays["teacher_answer_lse"][..., None]
            mask = shard_data["commentary_mask"][:, :logp.shape[1]]
            masses.append(np.exp(logp).sum(-1)[mask])
            for array in arrays.values():
                array.flush()
        masses = np.concatenate(masses)
        index = {"format": FORMAT, "format_version": FORMAT_VERSION, **self.meta, "samples": len(self.data),
                 "kept_mass": {"mean": float(masses.mean()), "min": float(masses.min())}, "shards": self.shards}
        (self.staging / INDEX_NAME).write_text(json.dumps(index, indent=1))
        self.index = index
        self.arrays = []
        os.replace(self.staging, self.directory)
        return self.directory

    def discard(self) -> None:
        self.arrays = []
        shutil.rmtree(self.staging, ignore_errors=True)


# --- reading --------------------------------------------------------------------------------------
class TeacherTargets:
    """A teacher-targets folder, memory-mapped; `check` binds it to a teacher, data, student and tau."""

    def __init__(self, directory):
        self.directory = Path(directory)
        path = self.directory / INDEX_NAME
        if not path.is_file():
            raise TeacherTargetsError(f"teacher targets {self.directory}: no {INDEX_NAME}; expected a folder written "
                                      f"by `rtvla-edge distill-data --teacher-targets`")
        label = f"teacher targets {path}"
        self.index = read_json(path, MAX_INDEX_BYTES, label=label, kind="a teacher-targets index",
                               error=TeacherTargetsError)
        if not isinstance(self.index, dict) or (self.index.get("format"), self.index.get("format_version")) != (
                FORMAT, FORMAT_VERSION):
            raise TeacherTargetsError(f"teacher targets {path}: expected format {FORMAT!r} version {FORMAT_VERSION}")
        check(self.index, INDEX, label=label, error=TeacherTargetsError)
        check_shards(self.index, self.directory, label, f"the targets folder {self.directory}", TeacherTargetsError)
        self.shards = [self._open_shard(shard) for shard in self.index["shards"]]
        self.starts = np.cumsum([0] + [s["samples"] for s in self.index["shards"]])[:-1]

    def check(self, *, teacher_sha256: str, data_sha256: str, student_tokens: int, temperature: float,
              teacher: str, data: str) -> None:
        i = self.index
        if i["teacher_sha256"] != teacher_sha256:
            raise TeacherTargetsError(f"teacher targets {self.directory} were made by another teacher (sha256 "
                                      f"{i['teacher_sha256'][:16]}...), not {teacher} ({teacher_sha256[:16]}...)")
        if i["data_sha256"] != data_sha256:
            raise TeacherTargetsError(f"teacher targets {self.directory} were made from other data (sha256 "
                                      f"{i['data_sha256'][:16]}...), not {data} ({data_sha256[:16]}...)")
        if i["student_visual_tokens"] != student_tokens:
            raise TeacherTargetsError(f"teacher targets {self.directory} pool V^T to {i['student_visual_tokens']} "
                                      f"tokens, this student has {student_tokens}; make them for this student")
        if i["temperature"] != temperature:
            raise TeacherTargetsError(f"teacher targets {self.directory} were made at KL temperature "
                                      f"{i['temperature']}, this run uses {temperature}")

    def __len__(self) -> int:
        return int(self.index["samples"])

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        shard = int(np.searchsorted(self.starts, i, side="right")) - 1
        row = i - int(self.starts[shard])
        return {key: np.array(array[row]) for key, array in self.shards[shard].items()}

    def _open_shard(self, shard: dict) -> dict[str, np.ndarray]:
        """A shard's arrays, each holding the shard's samples (and answer arrays its answer length)."""
        arrays = {key: self._load(self.directory / shard["dir"] / f"{key}.npy") for key in KEYS}
        for key, array in arrays.items():
            rows = (shard["samples"], shard["answer_length"]) if key in ANSWER_KEYS else (shard["samples"],)
            if array.shape[:len(rows)] != rows or array.dtype != DTYPES.get(key, np.float32):
                raise TeacherTargetsError(f"teacher targets {self.directory / shard['dir'] / key}.npy: expected "
                                          f"{np.dtype(DTYPES.get(key, np.float32)).name} {rows} + ..., found "
                                          f"{array.dtype.name} {array.shape}")
        return arrays

    def _load(self, path: Path) -> np.ndarray:
        try:
            return np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise TeacherTargetsError(f"teacher targets {path}: expected a .npy array ({exc})") from None


class WithTargets(Sequence):
    """A data set whose samples carry their teacher targets (the keys above), for `data.collate`."""

    def __init__(self, data, targets: TeacherTargets):
        if len(data) != len(targets):
            raise TeacherTargetsError(f"teacher targets hold {len(targets)} samples, the data {len(data)}")
        self.data, self.targets = data, targets
        self.max_token_id = data.max_token_id

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return {**self.data[i], **self.targets[i]}


# --- using them in a step -------------------------------------------------------------------------
def cached_driving_features(batch: dict[str, torch.Tensor]) -> DrivingFeatures:
    return DrivingFeatures(batch["teacher_path"], batch["teacher_speed_waypoints"], batch["teacher_visual"],
                           batch["teacher_queries"])


class CachedTeacherText:
    """The teacher's side of L_kl from stored targets; positions index the answer (token j -> j)."""

    def __init__(self, batch: dict[str, torch.Tensor]):
        self.target_mask = batch["commentary_mask"]  # (B, T): the teacher's valid run starts at 0
        self.ids = batch["teacher_answer_ids"].long()
        self.logits, self.lse = batch["teacher_answer_logits"], batch["teacher_answer_lse"]

    def kl_from(self, student_logits, batch, positions, temperature: float) -> torch.Tensor:
        return sparse_kl_loss(student_logits, self.ids[batch, positions], self.logits[batch, positions],
                              self.lse[batch, positions], temperature)
