"""Training samples for distillation: the contract, a synthetic data set, and the folder format.

A sample is a dict of numpy arrays:

    image            uint8 (Hs, Ws, 3)  RGB at the student's preprocess.resize_hw
    teacher_image    uint8 (Ht, Wt, 3)  RGB at the teacher's resize_hw (the same array when equal)
    speed            float32 (1,)       ego speed, m/s
    target_points    float32 (2, 2)     the next two route points, m, ego frame (x forward, y right)
    path             float32 (Hp, 2)    ground-truth path waypoints, 1 m apart (Hp = 20)
    speed_waypoints  float32 (Hw, 2)    ground-truth speed waypoints, 0.25 s apart (Hw = 10)
    commentary_ids   int64 (T,)         Qwen2 ids of the commentary answer, ending in <|im_end|>
    commentary_mask  bool (T,)          True on a prefix (the answer), False on the padding after it

Both images come from one camera frame through the deployed preprocessing of each model (bonnet
crop, then cv2 bicubic resize of that same crop to each model's size, then BGR -> RGB;
`runtime.preprocess.Preprocessor`), so student and teacher see the same field of view and the
student trains on exactly what the vehicle will feed it.

Folder format (`write_folder` / `DataFolder`): index.json plus one directory per shard holding one
.npy per key (teacher_image only where the teacher's view differs from the student's). Plain .npy
rather than .npz because .npy memory-maps: a shuffled batch reads the pages of its samples, not
whole shards.

    DIR/index.json   {"format": "rtvla-edge/distill-data", "format_version": 1, "samples": N,
                      "student_hw": [h, w], "teacher_hw": [h, w], "path_points": 20,
                      "speed_points": 10, "max_token_id": int, "source": str,
                      "shards": [{"dir": "shard-00000", "samples": n}, ...]}
    DIR/shard-00000/image.npy (n, Hs, Ws, 3) ... commentary_mask.npy (n, T)
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from rtvla_edge.core.config import PreprocessConfig, StudentConfig, TeacherConfig, to_dict
from rtvla_edge.core.errors import DistillDataError
from rtvla_edge.core.schema import Int, List, Object, String, check
from rtvla_edge.core.untrusted import contained, parse_json, read_bounded
from rtvla_edge.core.scenes import ego_state, synthetic_frame
from rtvla_edge.runtime.preprocess import Preprocessor

FORMAT = "rtvla-edge/distill-data"
FORMAT_VERSION = 1
INDEX_NAME = "index.json"
MAX_INDEX_BYTES = 4 << 20  # ~40 bytes a shard of 256 samples: 4 MiB indexes some 25 million samples
SIDE = Int(1, 16385)  # px, as the manifest bounds an image side
INDEX = Object({"samples": Int(0), "student_hw": List(SIDE, length=2), "teacher_hw": List(SIDE, length=2),
                "path_points": Int(1, 1025), "speed_points": Int(1, 1025), "max_token_id": Int(0, 2**31),
                "shards": List(Object({"dir": String(), "samples": Int(0)}, extra=True))},
               {"source": String(allow_empty=True)}, extra=True)
SHARD_SIZE = 256
PAD_ID = 0  # padding sits after the answer and is masked out of every loss; id 0 exists in any vocabulary
IM_END_ID = 151645  # <|im_end|>: the student's commentary stops on it, so every answer ends with it
STACKED_KEYS = ("image", "teacher_image", "speed", "target_points", "path", "speed_waypoints")  # fixed shapes
KEYS = (*STACKED_KEYS, "commentary_ids", "commentary_mask")
_DTYPES = {"image": np.uint8, "teacher_image": np.uint8, "speed": np.float32, "target_points": np.float32,
           "path": np.float32, "speed_waypoints": np.float32, "commentary_ids": np.int64,
           "commentary_mask": np.bool_}


# --- synthetic samples -----------------------------------------------------------------------------
# Qwen2 ids of "{lateral}{longitudinal}." (each sentence checked to encode as its parts concatenated).
LATERAL_IDS = {"straight": (10850, 7678), "left": (19389, 2115), "right": (19389, 1290)}  # "Go straight", "Turn left"
LONGITUDINAL_IDS = {"faster": (323, 4628, 705), "slower": (323, 6301, 1495),  # " and speed up", " and slow down"
                    "keep": (323, 2506, 279, 4628)}  # " and keep the speed"
DOT_ID = 13
CRUISE_SPEED = 10.0  # m/s on a straight road; curves lower it
SPEED_HORIZON_S = 2.5  # the 10 speed waypoints span 2.5 s


def arc_points(curvature: float, arc_length: np.ndarray) -> np.ndarray:
    """Points (len, 2) at the given arc lengths along the circle that leaves the ego origin heading +x.

    Written with sinc so that a straight road (curvature 0) needs no special case:
    sin(ks)/k = s sinc(ks/pi) and (1 - cos(ks))/k = s (ks/2) sinc(ks/2pi)^2.
    """
    theta = curvature * arc_length
    x = arc_length * np.sinc(theta / np.pi)
    y = arc_length * (theta / 2) * np.sinc(theta / (2 * np.pi)) ** 2
    return np.stack([x, y], axis=-1).astype(np.float32)


def synthetic_targets(speed: float, target_points: np.ndarray, path_points: int = 20,
                      speed_points: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth from geometry: drive the arc through the first target point.

    path: `path_points` points 0, 1, ... m along the arc. speed waypoints: positions every 0.25 s
    under constant acceleration towards a target speed that curves lower. commentary: which way
    the arc turns and whether the car speeds up, as Qwen2 ids ending in <|im_end|>.
    """
    x1, y1 = (float(v) for v in target_points[0])
    curvature = 2 * y1 / (x1 ** 2 + y1 ** 2)  # the circle through the origin, tangent to +x, through point 1
    path = arc_points(curvature, np.arange(path_points, dtype=np.float64))
    target_speed = CRUISE_SPEED / (1 + 30 * abs(curvature))
    accel = float(np.clip((target_speed - speed) / SPEED_HORIZON_S, -3.0, 2.0))
    t = SPEED_HORIZON_S / speed_points * np.arange(1, speed_points + 1)
    t_moving = t if accel >= 0 else np.minimum(t, speed / -accel)  # braking stops, never reverses
    speed_waypoints = arc_points(curvature, speed * t_moving + accel * t_moving ** 2 / 2)
    lateral = "straight" if abs(curvature) < 0.01 else ("right" if curvature > 0 else "left")
    longitudinal = "faster" if target_speed - speed > 1 else ("slower" if target_speed - speed < -1 else "keep")
    commentary = np.array([*LATERAL_IDS[lateral], *LONGITUDINAL_IDS[longitudinal], DOT_ID, IM_END_ID], np.int64)
    return path, speed_waypoints, commentary


class CameraViews:
    """One BGR camera frame -> (student image, teacher image), each through its model's preprocessing."""

    def __init__(self, student: PreprocessConfig, teacher: PreprocessConfig):
        self.student = Preprocessor(to_dict(student))
        self.teacher = Preprocessor(to_dict(teacher))
        self.same = to_dict(student) == to_dict(teacher)

    def __call__(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        image = self.student(frame)[0].copy()  # the preprocessor reuses its buffer
        return image, (image if self.same else self.teacher(frame)[0].copy())


class SyntheticData(Sequence):
    """`samples` seeded synthetic samples: `scenes.synthetic_frame` camera frames, `scenes.ego_state`
    ego state, and `synthetic_targets` ground truth. Sample i depends only on (seed, i)."""

    def __init__(self, samples: int, student: StudentConfig, teacher: TeacherConfig, seed: int = 0):
        self.samples, self.seed = samples, seed
        self.views = CameraViews(student.preprocess, teacher.preprocess)
        self.camera = student.camera
        self.path_points, self.speed_points = student.driving.num_path, student.driving.num_speed
        self.max_token_id = IM_END_ID

    def __len__(self) -> int:
        return self.samples

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if not 0 <= i < self.samples:
            raise IndexError(i)
        seed = (self.seed << 32) + i
        image, teacher_image = self.views(synthetic_frame(seed, self.camera.width, self.camera.height))
        speed, target_points = ego_state(seed)
        path, speed_waypoints, commentary = synthetic_targets(float(speed[0]), target_points,
                                                              self.path_points, self.speed_points)
        return {"image": image, "teacher_image": teacher_image, "speed": speed, "target_points": target_points,
                "path": path, "speed_waypoints": speed_waypoints, "commentary_ids": commentary,
                "commentary_mask": np.ones(len(commentary), np.bool_)}


# --- batches ---------------------------------------------------------------------------------------
def collate(samples: Sequence[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    """Stack samples into a batch; commentary is cut or padded to the longest answer in the batch.

    Keys beyond the sample contract (stored teacher targets, `targets.py`) are stacked too; those
    indexed by answer token (`teacher_answer_*`) are cut or padded along it like the commentary.
    """
    longest = max(int(s["commentary_mask"].sum()) for s in samples)
    batch = {key: torch.from_numpy(np.stack([s[key] for s in samples])) for key in STACKED_KEYS}
    ids = np.full((len(samples), longest), PAD_ID, np.int64)
    mask = np.zeros((len(samples), longest), np.bool_)
    for row, s in enumerate(samples):
        n = int(s["commentary_mask"].sum())
        ids[row, :n], mask[row, :n] = s["commentary_ids"][:n], True
    batch["commentary_ids"], batch["commentary_mask"] = torch.from_numpy(ids), torch.from_numpy(mask)
    for key in samples[0].keys() - set(KEYS):
        rows = [s[key] for s in samples]
        if key.startswith("teacher_answer_"):  # padding is never read: every loss masks it out
            rows = [np.pad(r[:longest], [(0, longest - min(len(r), longest))] + [(0, 0)] * (r.ndim - 1)) for r in rows]
        batch[key] = torch.from_numpy(np.stack(rows))
    return batch


def batch_indices(step: int, batch: int, samples: int, seed: int) -> list[int]:
    """The sample indices of training step `step`: epochs of seeded permutations, read in order.

    A pure function of its arguments, so a resumed run draws exactly the batches it would have.
    """
    orders = {}  # epoch -> its permutation; a batch spans at most a few epochs
    out = []
    for position in range(step * batch, (step + 1) * batch):
        epoch, offset = divmod(position, samples)
        if epoch not in orders:
            orders[epoch] = torch.randperm(samples, generator=torch.Generator().manual_seed(seed * 100_003 + epoch))
        out.append(int(orders[epoch][offset]))
    return out


def check_data(data, student: StudentConfig, teacher: TeacherConfig, where: str) -> None:
    """A data set must match the two models' resolutions, the student's horizons and its vocabulary."""
    sample = data[0]
    expected = {"image": (*student.preprocess.resize_hw, 3), "teacher_image": (*teacher.preprocess.resize_hw, 3),
                "path": (student.driving.num_path, 2), "speed_waypoints": (student.driving.num_speed, 2)}
    for key, shape in expected.items():
        if tuple(sample[key].shape) != shape:
            raise DistillDataError(
                f"data {where}: {key} is {tuple(sample[key].shape)}, the models need {shape}; write the data "
                f"for these models (rtvla-edge distill-data --student-profile ... --teacher-profile ...)"
            )
    vocab = min(student.decoder.vocab_size, teacher.llm.vocab_size)
    if data.max_token_id >= vocab:
        raise DistillDataError(f"data {where}: commentary token id {data.max_token_id} is outside the "
                               f"models' vocabulary of {vocab}")


# --- the folder format -------------------------------------------------------------------------------
def write_folder(directory, data: Sequence[dict[str, np.ndarray]], source: str) -> Path:
    """Write `data` as shards + index.json, atomically: built in a hidden sibling, renamed into place."""
    directory = Path(directory)
    if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
        raise DistillDataError(f"data {directory}: expected a new or empty directory, found an existing "
                               f"{'file' if not directory.is_dir() else 'non-empty directory'}")
    if not directory.parent.is_dir():
        raise DistillDataError(f"data {directory}: parent directory {directory.parent} does not exist")
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        first = data[0]
        shards, max_token_id = [], 0
        for start in range(0, len(data), SHARD_SIZE):
            chunk = [data[i] for i in range(start, min(start + SHARD_SIZE, len(data)))]
            name = f"shard-{start // SHARD_SIZE:05d}"
            _write_shard(tmp / name, chunk)
            max_token_id = max(max_token_id, *(int(s["commentary_ids"][s["commentary_mask"]].max()) for s in chunk))
            shards.append({"dir": name, "samples": len(chunk)})
        index = {"format": FORMAT, "format_version": FORMAT_VERSION, "samples": len(data),
                 "student_hw": list(first["image"].shape[:2]), "teacher_hw": list(first["teacher_image"].shape[:2]),
                 "path_points": int(first["path"].shape[0]), "speed_points": int(first["speed_waypoints"].shape[0]),
                 "max_token_id": max_token_id, "source": source, "shards": shards}
        (tmp / INDEX_NAME).write_text(json.dumps(index, indent=2))
        if directory.exists():
            directory.rmdir()  # empty (checked above); rename cannot replace a directory on every OS
        os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def _write_shard(path: Path, samples: list[dict]) -> None:
    path.mkdir()
    longest = max(len(s["commentary_ids"]) for s in samples)
    # The teacher's view is stored only where it differs from the student's (another size or crop).
    same_view = all(s["teacher_image"].shape == s["image"].shape and np.array_equal(s["teacher_image"], s["image"])
                    for s in samples)
    for key in KEYS:
        if key == "teacher_image" and same_view:
            continue
        if key.startswith("commentary"):
            fill = PAD_ID if key == "commentary_ids" else False
            rows = [np.pad(s[key], (0, longest - len(s[key])), constant_values=fill) for s in samples]
        else:
            rows = [s[key] for s in samples]
        np.save(path / f"{key}.npy", np.stack(rows).astype(_DTYPES[key]), allow_pickle=False)


def read_index(directory: Path) -> tuple[bytes, dict]:
    """A data folder's index.json, its bytes (what `targets.data_sha256` hashes) and its checked
    content: of our format, every field the reader uses typed and in range, shards inside the folder."""
    path = directory / INDEX_NAME
    if not path.is_file():
        found = "none" if directory.is_dir() else "no such folder"
        raise DistillDataError(f"data {directory}: expected a folder written by `rtvla-edge distill-data` "
                               f"with an {INDEX_NAME}, found {found}")
    label = f"data {path}"
    raw = read_bounded(path, MAX_INDEX_BYTES, label=label, error=DistillDataError, kind="a data index")
    index = parse_json(raw, label=label, kind="a data index", error=DistillDataError)
    if not isinstance(index, dict) or index.get("format") != FORMAT or index.get("format_version") != FORMAT_VERSION:
        found = {k: index.get(k) for k in ("format", "format_version")} if isinstance(index, dict) else index
        raise DistillDataError(f"data {path}: expected format {FORMAT!r} version {FORMAT_VERSION}, found {found!r}")
    check(index, INDEX, label=label, error=DistillDataError)
    check_shards(index, directory, label, f"the data folder {directory}", DistillDataError)
    return raw, index


def check_shards(index: dict, directory: Path, label: str, folder: str, error: type[DistillDataError]) -> None:
    """An index's shard folders inside `directory`, each named once, their samples adding up to the
    index's: checked before any shard is opened (an index naming one shard 1,000 times would open
    its arrays 1,000 times)."""
    first: dict[str, int] = {}
    for i, shard in enumerate(index["shards"]):
        where = f"{label}: shards[{i}].dir {shard['dir']!r}"
        contained(directory, shard["dir"], subject=where, folder=folder, error=error)
        if first.setdefault(shard["dir"], i) != i:
            raise error(f"{where} repeats shards[{first[shard['dir']]}]")
    held = sum(shard["samples"] for shard in index["shards"])
    if held != index["samples"]:
        raise error(f"{label}: says {index['samples']} samples, its shards hold {held}")


class DataFolder(Sequence):
    """Reads a folder `write_folder` wrote; shapes are checked on open, values per sample read.

    Arrays are memory-mapped read-only; `__getitem__` returns copies, so a sample outlives the map.
    """

    def __init__(self, directory):
        self.directory = Path(directory)
        _, index = read_index(self.directory)
        self.student_hw, self.teacher_hw = tuple(index["student_hw"]), tuple(index["teacher_hw"])
        self.max_token_id = int(index["max_token_id"])
        self.shards, self.starts = [], []
        for shard in index["shards"]:
            self.starts.append(sum(len(s["speed"]) for s in self.shards))
            self.shards.append(self._open_shard(shard, index))
        self.samples = index["samples"]  # what the shards hold: check_shards, and each array's rows

    def __len__(self) -> int:
        return self.samples

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if not 0 <= i < self.samples:
            raise IndexError(i)
        shard_no = int(np.searchsorted(self.starts, i, side="right")) - 1
        shard, row = self.shards[shard_no], i - self.starts[shard_no]
        sample = {key: np.array(shard[key][row]) for key in shard}
        sample.setdefault("teacher_image", sample["image"])
        self._check_values(sample, f"{self.directory} sample {i} (shard {shard_no}, row {row})")
        return sample

    def commentary_ids(self):
        """Every sample's answer ids (before its padding), read without touching the images."""
        for shard in self.shards:
            for ids, mask in zip(shard["commentary_ids"], shard["commentary_mask"]):
                yield np.array(ids[mask])

    def _open_shard(self, shard: dict, index: dict) -> dict[str, np.ndarray]:
        n, folder = shard["samples"], self.directory / shard["dir"]  # inside the folder (read_index)
        expected = {"image": (n, *index["student_hw"], 3), "speed": (n, 1), "target_points": (n, 2, 2),
                    "path": (n, index["path_points"], 2), "speed_waypoints": (n, index["speed_points"], 2),
                    "commentary_ids": (n, None), "commentary_mask": (n, None)}  # None: the shard's answer length
        if index["teacher_hw"] != index["student_hw"] or (folder / "teacher_image.npy").exists():
            expected["teacher_image"] = (n, *index["teacher_hw"], 3)
        arrays = {key: self._load(folder / f"{key}.npy") for key in expected}
        answer_length = arrays["commentary_ids"].shape[-1]
        for key, shape in expected.items():
            shape = tuple(answer_length if d is None else d for d in shape)
            if arrays[key].shape != shape or arrays[key].dtype != _DTYPES[key]:
                raise DistillDataError(f"data {folder / key}.npy: expected {np.dtype(_DTYPES[key]).name} {shape}, "
                                       f"found {arrays[key].dtype.name} {arrays[key].shape}")
        return arrays

    @staticmethod
    def _load(path: Path) -> np.ndarray:
        try:
            return np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DistillDataError(f"data {path}: expected a .npy array ({exc})") from None

    def _check_values(self, sample: dict, where: str) -> None:
        for key in ("speed", "target_points", "path", "speed_waypoints"):
            if not np.isfinite(sample[key]).all():
                raise DistillDataError(f"data {where}: {key} holds non-finite values")
        mask, ids = sample["commentary_mask"], sample["commentary_ids"]
        n = int(mask.sum())
        if n == 0 or not mask[:n].all():
            raise DistillDataError(f"data {where}: commentary_mask must be True on a non-empty prefix, "
                                   f"found {mask.tolist()}")
        if ids[:n].min() < 0 or ids[:n].max() > self.max_token_id:
            raise DistillDataError(f"data {where}: commentary ids must lie in [0, {self.max_token_id}], "
                                   f"found [{ids[:n].min()}, {ids[:n].max()}]")
