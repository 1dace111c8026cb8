"""Hugging Face folders (Qwen2ForCausalLM, LlamaForCausalLM; safetensors, sharded or not) through
`rtvla-edge import`, against transformers' own forward and greedy decoding; and their bad inputs."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from click.testing import CliRunner

from rtvla_edge.cli import main
from rtvla_edge.core.errors import MissingShardError, SourceConfigMismatchError, SourceFormatError, SourceTensorError
from rtvla_edge.core.profiles import load_profile
from rtvla_edge.interchange import import_weights
from rtvla_edge.models.checkpoint import load_checkpoint
from rtvla_edge.models.decoder import greedy_generate
from tests.conftest import SHARED_TOKENIZER
from tests.interchange.tiny import hf_greedy, student_profile, widen

transformers = pytest.importorskip("transformers", reason="the reference models need transformers (test extra)")
pytest.importorskip("safetensors", reason="Hugging Face folders are read with safetensors (test extra)")

SIZES = dict(vocab_size=80, hidden_size=48, intermediate_size=96, num_hidden_layers=2, num_attention_heads=6,
             num_key_value_heads=2, rms_norm_eps=1e-6)
CASES = {  # (class, config class, extra config, shard size): Qwen2 untied and sharded, Llama tied in one file
    "qwen2": (transformers.Qwen2ForCausalLM, transformers.Qwen2Config, dict(tie_word_embeddings=False), "20KB"),
    "llama": (transformers.LlamaForCausalLM, transformers.LlamaConfig,
              dict(tie_word_embeddings=True, rope_theta=30000.0), "5GB"),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def hf_model(request, tmp_path_factory):
    cls, config_cls, extra, shard = CASES[request.param]
    config = config_cls(**SIZES, **extra)
    torch.manual_seed(0)
    model = widen(cls(config))
    root = tmp_path_factory.mktemp(request.param)
    model.save_pretrained(root / "hf", max_shard_size=shard)
    return request.param, model, root / "hf", student_profile(root / "student.toml", config)


def test_import_matches_transformers_logits_and_32_greedy_tokens(hf_model, tmp_path):
    name, model, folder, profile = hf_model
    out = tmp_path / "student.pt"
    result = CliRunner().invoke(main, ["import", str(folder), "-o", str(out), "--profile", str(profile), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    count = 27 if name == "qwen2" else 20  # Qwen2: q/k/v biases and an untied lm_head; Llama: neither
    assert report["format"] == f"hf-{name}"
    assert report["tensors"] == {"source": count, "used": count, "dropped": 0}
    assert ("model.safetensors.index.json" in report["files"]) == (name == "qwen2")
    decoder = load_checkpoint(out).model.decoder
    ids = torch.randint(0, 80, (2, 9), generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        ours, _ = decoder(ids, last_only=False)
        ref = model(ids).logits
    assert (ours - ref).abs().max() < 1e-5
    prompt = ids[:, :3]
    assert torch.equal(greedy_generate(decoder, None, prompt, 32).tokens, hf_greedy(model, prompt, 32))


def test_profile_mismatch_names_both_values(hf_model, tmp_path):
    name, _, folder, _ = hf_model
    with pytest.raises(SourceConfigMismatchError) as err:
        import_weights(folder, tmp_path / "x.pt", profile="rtvla-tiny")
    message = str(err.value)
    assert message.startswith(str(folder))
    assert "hidden_size = 48 vs decoder.transformer.hidden = 32" in message
    assert "vocab_size = 80 vs decoder.vocab_size = 151655" in message
    assert not (tmp_path / "x.pt").exists()


def test_bf16_weights_are_widened_and_said_so(tmp_path):
    config = transformers.LlamaConfig(**SIZES, tie_word_embeddings=True)
    model = widen(transformers.LlamaForCausalLM(config)).to(torch.bfloat16)
    model.save_pretrained(tmp_path / "hf")
    result = import_weights(tmp_path / "hf", tmp_path / "s.pt", profile=str(student_profile(tmp_path / "p.toml", config)))
    assert result.widened == {"bfloat16": 20}
    assert result.metadata["import"]["widened_to_fp32"] == {"bfloat16": 20}
    weight = load_checkpoint(tmp_path / "s.pt").model.decoder.embed_tokens.weight
    assert weight.dtype == torch.float32
    assert torch.equal(weight, model.model.embed_tokens.weight.float())  # bf16 -> fp32 is exact


def test_other_architecture_is_refused(hf_model, tmp_path):
    _, _, folder, profile = hf_model
    copy = shutil.copytree(folder, tmp_path / "hf")
    config = json.loads((copy / "config.json").read_text())
    (copy / "config.json").write_text(json.dumps({**config, "architectures": ["MistralForCausalLM"]}))
    with pytest.raises(SourceFormatError, match=r"config.json: architectures is \['MistralForCausalLM'\]; import reads"):
        import_weights(copy, tmp_path / "x.pt", profile=str(profile))


def test_missing_shard_names_index_and_shard(hf_model, tmp_path):
    name, _, folder, profile = hf_model
    if name != "qwen2":
        pytest.skip("the Llama case is saved unsharded")
    copy = shutil.copytree(folder, tmp_path / "hf")
    shard = sorted(set(json.loads((copy / "model.safetensors.index.json").read_text())["weight_map"].values()))[2]
    (copy / shard).unlink()
    with pytest.raises(MissingShardError) as err:
        import_weights(copy, tmp_path / "x.pt", profile=str(profile))
    assert str(err.value).startswith(f"{copy / 'model.safetensors.index.json'} names shard {shard}, which is "
                                     f"not in {copy}; it holds 1 tensor(s), e.g. model.")


def test_shape_that_does_not_fit_names_file_and_tensor(tmp_path):
    from safetensors.torch import load_file, save_file

    config = transformers.LlamaConfig(**SIZES, tie_word_embeddings=True)
    transformers.LlamaForCausalLM(config).save_pretrained(tmp_path / "hf")
    weights = load_file(tmp_path / "hf" / "model.safetensors")
    weights["model.layers.1.mlp.up_proj.weight"] = weights["model.layers.1.mlp.up_proj.weight"][:64].contiguous()
    save_file(weights, tmp_path / "hf" / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(SourceTensorError) as err:
        import_weights(tmp_path / "hf", tmp_path / "x.pt", profile=str(student_profile(tmp_path / "p.toml", config)))
    assert str(err.value) == (
        f"{tmp_path / 'hf'}: tensor model.layers.1.mlp.up_proj.weight (in model.safetensors) has shape (64, 48), "
        f"expected (96, 48) for decoder.stack.layers.1.mlp.up_proj.weight")


@pytest.mark.skipif(not SHARED_TOKENIZER.is_file(), reason="needs the shared Qwen2 tokenizer (shared/data)")
def test_tokenizer_beside_the_weights_goes_into_the_checkpoint(tmp_path):
    config = transformers.Qwen2Config(vocab_size=151655, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                      num_attention_heads=4, num_key_value_heads=2, tie_word_embeddings=True)
    widen(transformers.Qwen2ForCausalLM(config)).save_pretrained(tmp_path / "hf")
    shutil.copyfile(SHARED_TOKENIZER, tmp_path / "hf" / "tokenizer.json")
    profile = student_profile(tmp_path / "p.toml", config, language="")  # Qwen2's prompt ids: the default
    result = import_weights(tmp_path / "hf", tmp_path / "s.pt", profile=str(profile))
    assert "tokenizer.json" in result.metadata["import"]["files"]
    loaded = load_checkpoint(tmp_path / "s.pt")
    assert loaded.tokenizer_json == SHARED_TOKENIZER.read_text(encoding="utf-8")  # the bundle: test_gguf.py


def test_qwen2_folder_fills_the_teachers_llm(tmp_path):
    t = load_profile("simlingo-tiny").config.llm.transformer
    config = transformers.Qwen2Config(vocab_size=151655, hidden_size=t.hidden, intermediate_size=t.ffn,
                                      num_hidden_layers=t.layers, num_attention_heads=t.heads,
                                      num_key_value_heads=t.kv_heads, rope_theta=t.rope_theta, rms_norm_eps=t.norm_eps,
                                      tie_word_embeddings=False)
    model = widen(transformers.Qwen2ForCausalLM(config))
    model.save_pretrained(tmp_path / "hf")
    result = import_weights(tmp_path / "hf", tmp_path / "t.pt", profile="simlingo-tiny")
    assert result.imported == ["decoder"] and result.seeded == ["vision", "projector", "adaptors"]
    teacher = load_checkpoint(tmp_path / "t.pt").model
    ids = torch.randint(0, 151655, (1, 6), generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        assert (teacher.llm(ids, last_only=False)[0] - model(ids).logits).abs().max() < 1e-5


@pytest.mark.skipif(not SHARED_TOKENIZER.is_file(), reason="needs the shared Qwen2 tokenizer (shared/data)")
def test_language_ids_derived_from_a_tokenizer_are_the_hard_coded_qwen2_ones():
    """The derivation that gives SmolLM2 its prompt ids, checked where the answer is known."""
    from rtvla_edge.core.config import LanguageConfig
    from rtvla_edge.interchange.targets import language_from_tokenizer

    assert language_from_tokenizer(SHARED_TOKENIZER.read_text(encoding="utf-8"), 100) == LanguageConfig()


def test_info_shows_provenance(hf_model, tmp_path):
    name, _, folder, profile = hf_model
    import_weights(folder, tmp_path / "s.pt", profile=str(profile), seed=7)
    result = CliRunner().invoke(main, ["info", str(tmp_path / "s.pt")])
    assert result.exit_code == 0, result.output
    config_hash = json.loads(CliRunner().invoke(main, ["info", str(tmp_path / "s.pt"), "--json"]).stdout)[
        "metadata"]["import"]["files"]["config.json"]
    assert f"import 1: decoder from hf-{name} {folder}" in result.output
    assert f"sha256 {config_hash}  config.json" in result.output
    assert "seeded (random, untrained): vision, driving, resampler (seed 7)" in result.output
