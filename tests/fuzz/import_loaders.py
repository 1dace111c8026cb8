"""The weights-import and training-data loaders of files handed in, each with a valid seed and its
mutations: a Hugging Face config.json, a sharded safetensors index, a safetensors file, a GGUF file,
SimLingo's Hydra config.yaml, a distillation data index and a teacher-targets index (`loaders.py`
says what a Loader is)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

from tests.fuzz import mutations
from tests.fuzz.loaders import Loader, _json

# --- weights interchange: config.json, safetensors index and file, GGUF, Hydra config.yaml -----------
QWEN2_CONFIG = {"architectures": ["Qwen2ForCausalLM"], "hidden_size": 32, "num_attention_heads": 4,
                "num_key_value_heads": 2, "num_hidden_layers": 2, "intermediate_size": 64, "rms_norm_eps": 1e-6,
                "vocab_size": 96, "rope_theta": 10000.0, "tie_word_embeddings": True, "hidden_act": "silu",
                "use_sliding_window": False, "rope_scaling": None, "torch_dtype": "float32"}


def build_hf_config(root: Path) -> Path:
    (root / "hf").mkdir()
    path = root / "hf" / "config.json"
    path.write_text(json.dumps(QWEN2_CONFIG, indent=2))
    return path


def load_hf_config(root: Path):
    from rtvla_edge.interchange.hf_config import architecture, decoder_from_config, read_config_json

    config = read_config_json(root / "hf")
    return decoder_from_config(config, architecture(config, "config.json"), "config.json")


def _safetensors(path: Path, tensors: dict[str, np.ndarray]) -> Path:
    from safetensors.numpy import save_file

    save_file(tensors, str(path), metadata={"format": "pt"})
    return path


def build_hf_index(root: Path) -> Path:
    folder = root / "hf-sharded"
    folder.mkdir()
    shards = {"model-00001-of-00002.safetensors": {"a.weight": np.ones((4, 4), np.float32)},
              "model-00002-of-00002.safetensors": {"b.weight": np.zeros((2, 3), np.float32),
                                                   "c.bias": np.arange(3, dtype=np.float32)}}
    for name, tensors in shards.items():
        _safetensors(folder / name, tensors)
    index = {"metadata": {"total_size": 76}, "weight_map": {key: name for name, t in shards.items() for key in t}}
    path = folder / "model.safetensors.index.json"
    path.write_text(json.dumps(index, indent=2))
    return path


def load_hf_index(root: Path):
    from rtvla_edge.interchange.tensor_files import read_hf_folder

    return read_hf_folder(root / "hf-sharded")


def build_safetensors(root: Path) -> Path:
    return _safetensors(root / "weights.safetensors", {"w": np.ones((3, 5), np.float32),
                                                       "b": np.arange(4, dtype=np.int64)})


def load_safetensors(root: Path):
    from rtvla_edge.interchange.tensor_files import read_weights_file

    return read_weights_file(root / "weights.safetensors")


def safetensors_header_mutations(seed: bytes):
    """The header length (the first 8 bytes) set absurd, or the header's JSON mutated in structure."""
    length = int.from_bytes(seed[:8], "little")
    header, data = json.loads(seed[8:8 + length]), seed[8 + length:]

    def rebuilt(text: bytes) -> bytes:
        return struct.pack("<Q", len(text)) + text + data

    return st.one_of(mutations.u64_fields(seed, [0]),
                               mutations.json_document(header).map(rebuilt)).flatmap(mutations.bytes_mutated)


def build_gguf(root: Path) -> Path:
    import gguf

    path = root / "model.gguf"
    writer = gguf.GGUFWriter(str(path), "llama")
    for add, value in ((writer.add_block_count, 1), (writer.add_embedding_length, 32),
                       (writer.add_feed_forward_length, 64), (writer.add_head_count, 4), (writer.add_head_count_kv, 2),
                       (writer.add_rope_freq_base, 10000.0), (writer.add_layer_norm_rms_eps, 1e-5)):
        add(value)
    writer.add_tokenizer_model("gpt2")
    writer.add_tokenizer_pre("smollm")
    writer.add_token_list([f"t{i}" for i in range(16)])
    writer.add_token_types([1] * 16)
    writer.add_token_merges([])
    writer.add_tensor("token_embd.weight", np.ones((16, 32), np.float32))
    writer.add_tensor("output_norm.weight", np.ones(32, np.float32))
    writer.write_header_to_file(), writer.write_kv_data_to_file(), writer.write_tensors_to_file()
    writer.close()
    return path


def load_gguf(root: Path):
    from rtvla_edge.interchange.gguf_source import read_gguf

    return read_gguf(root / "model.gguf")


def build_hydra(root: Path) -> Path:
    run = root / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / "checkpoints" / "epoch=013.ckpt").mkdir(parents=True)
    (run / "checkpoints" / "epoch=013.ckpt" / "pytorch_model.pt").write_bytes(b"")
    path = run / ".hydra" / "config.yaml"
    path.write_text("model:\n  language_model:\n    variant: OpenGVLab/InternVL2-1B\n    lora: true\n"
                    "    lora_alpha: 64\n    lora_r: 32\n    lora_dropout: 0.1\ndata:\n  batch_size: 8\n")
    return path


def load_hydra(root: Path):
    from rtvla_edge.interchange.file_import import read_hydra_config

    return read_hydra_config(root / "run" / "checkpoints" / "epoch=013.ckpt" / "pytorch_model.pt")


def hydra_mutations(seed: bytes):
    import yaml

    return mutations.hostile_yaml(yaml.safe_load(seed))


# --- training data: a distillation folder's index, a teacher-targets index --------------------------
def build_distill_data(root: Path) -> Path:
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.distill.data import SyntheticData, write_folder

    data = SyntheticData(2, load_profile("rtvla-tiny").config, load_profile("simlingo-tiny").config, seed=0)
    return write_folder(root / "data", [data[0], data[1]], source="fuzz seed") / "index.json"


def load_distill_data(root: Path):
    from rtvla_edge.distill.data import DataFolder

    data = DataFolder(root / "data")
    return data[0] if len(data) else None


def build_teacher_targets(root: Path) -> Path:
    from rtvla_edge.distill.targets import DTYPES, FORMAT, FORMAT_VERSION, KEYS

    folder = root / "targets"
    (folder / "shard-00000").mkdir(parents=True)
    shapes = {"teacher_path": (2, 20, 2), "teacher_speed_waypoints": (2, 10, 2), "teacher_visual": (2, 4, 8),
              "teacher_queries": (2, 30, 8), "teacher_answer_ids": (2, 3, 4), "teacher_answer_logits": (2, 3, 4),
              "teacher_answer_lse": (2, 3)}
    for key in KEYS:
        np.save(folder / "shard-00000" / f"{key}.npy", np.zeros(shapes[key], DTYPES.get(key, np.float32)))
    index = {"format": FORMAT, "format_version": FORMAT_VERSION, "teacher_sha256": "a" * 64, "data_sha256": "b" * 64,
             "samples": 2, "student_visual_tokens": 4, "top_k": 4, "temperature": 1.0,
             "kept_mass": {"mean": 0.9, "min": 0.8}, "teacher": "t.pt", "data": "data",
             "shards": [{"dir": "shard-00000", "samples": 2, "answer_length": 3}]}
    path = folder / "index.json"
    path.write_text(json.dumps(index, indent=1))
    return path


def load_teacher_targets(root: Path):
    from rtvla_edge.distill.targets import TeacherTargets

    targets = TeacherTargets(root / "targets")
    return targets[0] if len(targets) else None


LOADERS = [
    Loader("hf config.json", build_hf_config, _json(), load_hf_config),
    Loader("safetensors index", build_hf_index, _json(), load_hf_index),
    Loader("safetensors file", build_safetensors, safetensors_header_mutations, load_safetensors),
    Loader("gguf file", build_gguf, lambda seed: mutations.hostile_binary(seed, [8, 16, 24]), load_gguf),
    Loader("hydra config.yaml", build_hydra, hydra_mutations, load_hydra),
    Loader("distill data index", build_distill_data, _json(), load_distill_data),
    Loader("teacher targets index", build_teacher_targets, _json(), load_teacher_targets),
]
