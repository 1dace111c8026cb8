"""Weights import's doors: config.json types and ranges, a safetensors index's shard paths, safetensors
and GGUF headers, SimLingo's Hydra YAML; each refused with a SourceFormatError naming field and bound."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from rtvla_edge.core.errors import SourceFormatError
from rtvla_edge.interchange.hf_config import architecture, decoder_from_config, read_config_json
from tests.fuzz.import_loaders import QWEN2_CONFIG, build_gguf, build_hf_index, build_hydra, build_safetensors


def load_config(folder):
    config = read_config_json(folder)
    return decoder_from_config(config, architecture(config, "c"), str(folder / "config.json"))


@pytest.mark.parametrize("field, value, message", [
    ("hidden_size", "32", "field 'hidden_size': expected an int in [1, 65537), found \"32\""),
    ("hidden_size", [32], "field 'hidden_size': expected an int in [1, 65537), found a list of 1"),
    ("hidden_size", None, "field 'hidden_size': expected an int in [1, 65537), found null"),
    ("hidden_size", 32.5, "field 'hidden_size': expected an int in [1, 65537), found 32.5"),
    ("hidden_size", True, "field 'hidden_size': expected an int in [1, 65537), found true"),
    ("num_attention_heads", 0, "field 'num_attention_heads': expected an int in [1, 1025), found 0"),
    ("vocab_size", -96, "field 'vocab_size': expected an int in [1, 4194305), found -96"),
    ("num_hidden_layers", 10**12, "field 'num_hidden_layers': expected an int in [1, 1025), found 1000000000000"),
    ("rms_norm_eps", "1e-6", "field 'rms_norm_eps': expected a finite number in (0, 1], found \"1e-6\""),
    ("rope_theta", float("inf"), "field 'rope_theta': expected a finite number in (0, 1e+12], found Infinity"),
    ("tie_word_embeddings", 1, "field 'tie_word_embeddings': expected true or false or null, found 1"),
])
def test_config_json_types_and_ranges_name_the_field_and_bound(tmp_path, field, value, message):
    (tmp_path / "config.json").write_text(json.dumps({**QWEN2_CONFIG, field: value}))
    with pytest.raises(SourceFormatError) as info:
        load_config(tmp_path)
    assert str(info.value) == f"{tmp_path / 'config.json'} {message}"


def test_heads_that_do_not_divide_the_width_are_refused(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({**QWEN2_CONFIG, "num_attention_heads": 5}))
    with pytest.raises(SourceFormatError) as info:
        load_config(tmp_path)
    assert str(info.value) == (f"{tmp_path / 'config.json'}: hidden_size 32 must divide by num_attention_heads 5, "
                               f"and that by num_key_value_heads 2")
    (tmp_path / "config.json").write_text(json.dumps(QWEN2_CONFIG))
    assert load_config(tmp_path)[0].transformer.heads == 4


def test_a_deeply_nested_config_json_is_refused(tmp_path):
    (tmp_path / "config.json").write_text('{"a": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(SourceFormatError) as info:
        read_config_json(tmp_path)
    assert str(info.value) == (f"{tmp_path / 'config.json'} nests too deeply to be a Hugging Face config.json "
                               f"(100,001 levels, expected at most 32)")


@pytest.mark.parametrize("shard, message", [
    ("/etc/passwd", "is an absolute path; expected one inside the model folder"),
    ("../outside.safetensors", "escapes the model folder"),
    ("sub/../model-00001-of-00002.safetensors", "has a '..' part"),
])
def test_an_index_naming_a_shard_outside_its_folder_is_refused(tmp_path, shard, message):
    from rtvla_edge.interchange.tensor_files import read_hf_folder

    index = build_hf_index(tmp_path)
    (tmp_path / "outside.safetensors").write_bytes((index.parent / "model-00001-of-00002.safetensors").read_bytes())
    (index.parent / "sub").mkdir()
    data = json.loads(index.read_text())
    data["weight_map"]["a.weight"] = shard
    index.write_text(json.dumps(data))
    with pytest.raises(SourceFormatError) as info:
        read_hf_folder(index.parent)
    assert str(info.value).startswith(f"{index}: shard {shard!r} {message}")


def test_a_symlinked_shard_out_of_the_folder_is_refused(tmp_path):
    from rtvla_edge.interchange.tensor_files import read_hf_folder

    index = build_hf_index(tmp_path)
    shard = index.parent / "model-00001-of-00002.safetensors"
    shard.rename(tmp_path / "elsewhere.safetensors")
    shard.symlink_to(tmp_path / "elsewhere.safetensors")
    with pytest.raises(SourceFormatError, match=r"shard 'model-00001-of-00002\.safetensors' escapes the model folder"):
        read_hf_folder(index.parent)


# --- safetensors headers ---------------------------------------------------------------------------------
def rewrite_header(path, edit=None, length=None):
    data = path.read_bytes()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    text = json.dumps(edit(header) if edit else header).encode()
    path.write_bytes(struct.pack("<Q", length if length is not None else len(text)) + text + data[8 + n:])


@pytest.mark.parametrize("change, message", [
    (dict(length=2**60), "header length 1,152,921,504,606,846,976: expected 2 to"),
    (dict(edit=lambda h: {**h, "w": {**h["w"], "shape": [3, 5, 1000]}}),
     "tensor 'w' (F32 [3, 5, 1000]) spans bytes [32, 92) of the data; expected 60,000 bytes within its 92"),
    (dict(edit=lambda h: {**h, "w": {**h["w"], "dtype": "F128"}}), "header field 'w.dtype': expected one of"),
    (dict(edit=lambda h: {**h, "w": {**h["w"], "data_offsets": [0, 10**9]}}), "tensor 'w' (F32 [3, 5]) spans bytes"),
    (dict(edit=lambda h: {**h, "w": {**h["w"], "shape": [-3, 5]}}),
     "header field 'w.shape[0]': expected an int >= 0, found -3"),
])
def test_a_safetensors_header_out_of_bounds_is_named(tmp_path, change, message):
    from rtvla_edge.interchange.tensor_files import read_weights_file

    path = build_safetensors(tmp_path)
    rewrite_header(path, **change)
    with pytest.raises(SourceFormatError) as info:
        read_weights_file(path)
    assert str(info.value).startswith(f"{path}") and message in str(info.value)


# --- GGUF headers --------------------------------------------------------------------------------------
@pytest.mark.parametrize("offset, value, message", [
    (8, 2**40, "header tensor_count is 1,099,511,627,776, expected at most"),
    (16, 2**40, "header kv_count is 1,099,511,627,776, expected at most"),
    (24, 2**50, "metadata key #0 length is 1,125,899,906,842,624, expected at most"),
])
def test_absurd_gguf_header_counts_are_named_with_their_bound(tmp_path, offset, value, message):
    from rtvla_edge.interchange.gguf_source import read_gguf

    path = build_gguf(tmp_path)
    data = bytearray(path.read_bytes())
    data[offset:offset + 8] = struct.pack("<Q", value)
    path.write_bytes(bytes(data))
    with pytest.raises(SourceFormatError) as info:
        read_gguf(path)
    assert str(info.value).startswith(f"GGUF {path}: {message}")


def test_a_gguf_tensor_with_too_many_dims_or_bytes_outside_the_file_is_named(tmp_path):
    from rtvla_edge.interchange.gguf_source import read_gguf

    path = build_gguf(tmp_path)
    data = bytearray(path.read_bytes())
    at = data.find(b"output_norm.weight") + len("output_norm.weight")  # its n_dims follows its name
    data[at:at + 4] = struct.pack("<I", 7)
    path.write_bytes(bytes(data))
    with pytest.raises(SourceFormatError, match=r"tensor 'output_norm\.weight': n_dims is 7, expected 1 to 4$"):
        read_gguf(path)
    (tmp_path / "b").mkdir()
    path = build_gguf(tmp_path / "b")
    data = bytearray(path.read_bytes())
    at = data.find(b"token_embd.weight") + len("token_embd.weight") + 4  # its first dim
    data[at:at + 8] = struct.pack("<Q", 10**6)
    path.write_bytes(bytes(data))
    with pytest.raises(SourceFormatError, match=r"tensor 'token_embd\.weight' \(F32 \[1000000, 16\]\): 64,000,000 "
                                                r"bytes at offset 0, expected an offset aligned to 32 with the bytes "
                                                r"inside the [\d,]+ bytes of tensor data"):
        read_gguf(path)


def test_gguf_metadata_out_of_range_is_named(tmp_path):
    import gguf

    from rtvla_edge.interchange.gguf_source import read_gguf

    path = tmp_path / "zero.gguf"
    writer = gguf.GGUFWriter(str(path), "llama")
    writer.add_block_count(1), writer.add_embedding_length(32), writer.add_feed_forward_length(64)
    writer.add_head_count(0), writer.add_layer_norm_rms_eps(1e-5)
    writer.add_tensor("token_embd.weight", np.ones((16, 32), np.float32))
    writer.write_header_to_file(), writer.write_kv_data_to_file(), writer.write_tensors_to_file(), writer.close()
    with pytest.raises(SourceFormatError) as info:
        read_gguf(path)
    assert str(info.value) == (f"GGUF {path} metadata field 'llama.attention.head_count': expected an int in "
                               f"[1, 1025), found 0")


# --- SimLingo's Hydra config -----------------------------------------------------------------------------
LAUGHS = ('a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
          'b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\nc: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n'
          'd: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\ne: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\n')


@pytest.mark.parametrize("text, message", [
    (LAUGHS, "YAML anchors and aliases are refused (a config needs none, and aliases can expand without bound)"),
    ("model: " + "[" * 100 + "]" * 100 + "\n", "nests too deeply to be a Hydra config (more than 32 levels"),
    ("model:\n  language_model:\n    variant: 7\n", "field 'model.language_model.variant': expected a non-empty "
                                                    "string, found 7"),
    ("model:\n  language_model:\n    variant: x\n    lora_r: '32'\n",
     "field 'model.language_model.lora_r': expected an int >= 1 or null, found \"32\""),
    ("model: [1, 2]\n", "field 'model': expected an object, found a list of 2"),
])
def test_a_hostile_hydra_config_is_refused_by_name(tmp_path, text, message):
    from rtvla_edge.interchange.file_import import read_hydra_config

    config = build_hydra(tmp_path)
    config.write_text(text)
    with pytest.raises(SourceFormatError) as info:
        read_hydra_config(tmp_path / "run" / "checkpoints" / "epoch=013.ckpt" / "pytorch_model.pt")
    assert str(info.value).startswith(str(config)) and message in str(info.value)
