"""The teacher from SimLingo's released layout (PEFT LoRA merged) and from an InternVL2 folder; the
teacher's heads are SimLingo's."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from rtvla_edge.core.errors import LoraMismatchError, SourceConfigMismatchError, SourceFormatError
from rtvla_edge.core.profiles import load_profile
from rtvla_edge.interchange import import_weights
from rtvla_edge.models import build_model
from rtvla_edge.models.checkpoint import load_checkpoint

transformers = pytest.importorskip("transformers", reason="the Qwen2 reference needs transformers (test extra)")
pytest.importorskip("yaml", reason="SimLingo's Hydra config is YAML (pyyaml, test extra)")

LLM = "language_model.model.base_model.model."
VISION = "vision_model.image_encoder.model."
LINEARS = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj",
           "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")
RANK, ALPHA = 32, 64  # SimLingo's config: lora_r 32, lora_alpha 64


def test_teacher_heads_are_simlingos():
    """Shapes from SimLingo's DrivingAdaptor (RenzKa/simlingo, simlingo_training/models/adaptors/adaptors.py,
    mlp_dim 256): route_head Linear(H, 512)-SiLU-Linear(512, 256)-SiLU-Linear(256, 2, bias=False),
    speed_wps_head Linear(H, 256)-SiLU-Linear(256, 2, bias=False)."""
    teacher = build_model(load_profile("simlingo-tiny").config)
    h = teacher.cfg.llm.transformer.hidden
    shapes = {k: tuple(v.shape) for k, v in teacher.state_dict().items() if k.startswith(("route_head", "speed_wps"))}
    assert shapes == {"route_head.0.weight": (512, h), "route_head.0.bias": (512,), "route_head.2.weight": (256, 512),
                      "route_head.2.bias": (256,), "route_head.4.weight": (2, 256),
                      "speed_wps_head.0.weight": (256, h), "speed_wps_head.0.bias": (256,),
                      "speed_wps_head.2.weight": (2, 256)}
    assert [type(m) for m in teacher.route_head] == [nn.Linear, nn.SiLU, nn.Linear, nn.SiLU, nn.Linear]
    assert [type(m) for m in teacher.speed_wps_head] == [nn.Linear, nn.SiLU, nn.Linear]


class LoraLinear(nn.Module):
    """The explicit LoRA forward the merge must equal: base(x) + (alpha / r) * B(A(x))."""

    def __init__(self, base: nn.Linear, a: torch.Tensor, b: torch.Tensor):
        super().__init__()
        self.base, self.a, self.b = base, a, b

    def forward(self, x):
        return self.base(x) + (ALPHA / RANK) * (x @ self.a.T) @ self.b.T


@pytest.fixture(scope="module")
def simlingo(tmp_path_factory):
    """A state dict with SimLingo's key names and shapes (simlingo-tiny's dims), its Hydra config where the
    release puts it, and the reference: transformers' Qwen2 with explicit LoRA modules."""
    config = load_profile("simlingo-tiny").config
    t = config.llm.transformer
    hf = transformers.Qwen2Config(vocab_size=config.llm.vocab_size, hidden_size=t.hidden, intermediate_size=t.ffn,
                                  num_hidden_layers=t.layers, num_attention_heads=t.heads, num_key_value_heads=t.kv_heads,
                                  rope_theta=t.rope_theta, rms_norm_eps=t.norm_eps, tie_word_embeddings=False)
    torch.manual_seed(0)
    reference = transformers.Qwen2ForCausalLM(hf).eval()
    donor = build_model(config)  # vision, projector and adaptors with the teacher's (= SimLingo's) shapes
    gen = torch.Generator().manual_seed(1)
    state = {}
    for key, value in donor.state_dict().items():
        if key.startswith(("vision_model.", "mlp1.")):
            state[VISION + key] = value + 0.01 * torch.randn(value.shape, generator=gen)
        elif key.startswith("wp_encoder."):
            state[key] = value + 0.01 * torch.randn(value.shape, generator=gen)
        elif not key.startswith("llm."):
            state["adaptors.driving." + key] = value + 0.01 * torch.randn(value.shape, generator=gen)
    for key, value in reference.state_dict().items():
        module = key.rsplit(".", 1)[0]
        if key.startswith("model.layers.") and module.split(".", 3)[3] in LINEARS:
            state[LLM + module + ".base_layer." + key.rsplit(".", 1)[1]] = value
            if key.endswith(".weight"):
                a = torch.randn(RANK, value.shape[1], generator=gen) * 0.1
                b = torch.randn(value.shape[0], RANK, generator=gen) * 0.1
                state[LLM + module + ".lora_A.default.weight"], state[LLM + module + ".lora_B.default.weight"] = a, b
                parent, name = reference.get_submodule(module.rsplit(".", 1)[0]), module.rsplit(".", 1)[1]
                setattr(parent, name, LoraLinear(getattr(parent, name), a, b))
        else:
            state[LLM + key] = value
    # SimLingo's aliases of the LLM's own embedding and head (shared modules appear twice in a state dict).
    state[LLM + "embed_tokens.weight"] = state[LLM + "model.embed_tokens.weight"]
    state["adaptors.language.embed_tokens.weight"] = state[LLM + "model.embed_tokens.weight"]
    state["adaptors.language.lm_head.weight"] = state[LLM + "lm_head.weight"]
    run = tmp_path_factory.mktemp("simlingo") / "simlingo"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(
        "model:\n  language_model:\n    variant: OpenGVLab/InternVL2-1B\n    lora: true\n"
        f"    lora_alpha: {ALPHA}\n    lora_r: {RANK}\n    lora_dropout: 0.1\n")
    weights = run / "checkpoints" / "epoch=013.ckpt" / "pytorch_model.pt"
    weights.parent.mkdir(parents=True)
    torch.save(state, weights)
    return weights, state, reference


def test_simlingo_layout_imports_with_lora_merged(simlingo, tmp_path):
    weights, state, reference = simlingo
    result = import_weights(weights, tmp_path / "teacher.pt", profile="simlingo-tiny")
    assert result.source.format == "simlingo" and result.seeded == [] and result.metadata["trained"] is True
    assert result.imported == ["adaptors", "decoder", "projector", "vision"]
    assert sorted(result.dropped) == sorted([LLM + "embed_tokens.weight", "adaptors.language.embed_tokens.weight",
                                             "adaptors.language.lm_head.weight"])
    assert result.used + len(result.dropped) == len(state)
    assert any("alpha/r = 64/32 = 2" in note for note in result.source.notes)
    teacher = load_checkpoint(tmp_path / "teacher.pt").model
    ids = torch.randint(0, 151655, (2, 7), generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ours, _ = teacher.llm(ids, last_only=False)
        expected = reference(ids).logits  # base + explicit LoRA forward, never merged
    assert (ours - expected).abs().max() < 1e-4
    q = teacher.llm.stack.layers[1].self_attn.q_proj
    key = LLM + "model.layers.1.self_attn.q_proj."
    merged = state[key + "base_layer.weight"] + 2.0 * state[key + "lora_B.default.weight"] @ state[key + "lora_A.default.weight"]
    assert torch.allclose(q.weight, merged) and torch.equal(q.bias, state[key + "base_layer.bias"])
    hidden = torch.randn(1, 30, teacher.cfg.llm.transformer.hidden)
    head = {k.removeprefix("adaptors.driving.route_head."): v for k, v in state.items() if ".route_head." in k}
    steps = nn.functional.silu(nn.functional.silu(hidden[:, :20] @ head["0.weight"].T + head["0.bias"])
                               @ head["2.weight"].T + head["2.bias"]) @ head["4.weight"].T
    torch.testing.assert_close(teacher.waypoints(hidden)["path"], steps.cumsum(1))


def test_lora_rank_mismatch_names_file_and_tensor(simlingo, tmp_path):
    weights, state, _ = simlingo
    bad = dict(state)
    key = LLM + "model.layers.0.mlp.up_proj.lora_B.default.weight"
    bad[key] = bad[key][:, :16]
    path = tmp_path / "run" / "checkpoints" / "epoch=001.ckpt" / "pytorch_model.pt"
    path.parent.mkdir(parents=True)
    (tmp_path / "run" / ".hydra").mkdir()
    (tmp_path / "run" / ".hydra" / "config.yaml").write_text((weights.parents[2] / ".hydra" / "config.yaml").read_text())
    torch.save(bad, path)
    with pytest.raises(LoraMismatchError) as err:
        import_weights(path, tmp_path / "x.pt", profile="simlingo-tiny")
    assert str(err.value) == (f"{path}: LoRA module {LLM}model.layers.0.mlp.up_proj: lora_B (64, 16) @ lora_A "
                              f"(32, 32) does not fit base_layer.weight (64, 32) (expected B (out, r), A (r, in) "
                              f"with one rank r)")


def test_simlingo_without_its_hydra_config_is_refused(simlingo, tmp_path):
    torch.save(simlingo[1], tmp_path / "pytorch_model.pt")
    with pytest.raises(SourceFormatError, match=r"SimLingo's Hydra config is not where its release puts it"):
        import_weights(tmp_path / "pytorch_model.pt", tmp_path / "x.pt", profile="simlingo-tiny")


def test_internvl2_folder_fills_vision_projector_and_llm(simlingo, tmp_path):
    from safetensors.torch import save_file

    _, state, _ = simlingo
    config = load_profile("simlingo-tiny").config
    t, v = config.llm.transformer, config.vision
    reference = transformers.Qwen2ForCausalLM(transformers.Qwen2Config(
        vocab_size=config.llm.vocab_size, hidden_size=t.hidden, intermediate_size=t.ffn, num_hidden_layers=t.layers,
        num_attention_heads=t.heads, num_key_value_heads=t.kv_heads, rope_theta=t.rope_theta,
        rms_norm_eps=t.norm_eps, tie_word_embeddings=False)).eval()
    weights = {k.removeprefix(VISION): v for k, v in state.items() if k.startswith(VISION)}
    weights.update({"language_model." + k: v for k, v in reference.state_dict().items()})
    folder = tmp_path / "InternVL2-tiny"
    folder.mkdir()
    save_file({k: x.contiguous() for k, x in weights.items()}, folder / "model.safetensors")
    (folder / "config.json").write_text(json.dumps({
        "architectures": ["InternVLChatModel"], "downsample_ratio": 0.5,
        "llm_config": {**reference.config.to_dict(), "architectures": ["Qwen2ForCausalLM"]},
        "vision_config": {"hidden_size": v.width, "num_hidden_layers": v.depth, "num_attention_heads": v.heads,
                          "intermediate_size": v.ffn, "patch_size": v.patch_size, "image_size": v.image_size,
                          "layer_norm_eps": v.norm_eps, "qk_normalization": False, "norm_type": "layer_norm"}}))
    result = import_weights(folder, tmp_path / "teacher.pt", profile="simlingo-tiny")
    assert result.imported == ["decoder", "projector", "vision"] and result.seeded == ["adaptors"]
    assert result.used == len(weights) and not result.dropped
    record = result.metadata["import"]
    assert record["partly_initialised"] and record["seed"] == 0 and result.metadata["trained"] is False
    teacher = load_checkpoint(tmp_path / "teacher.pt").model
    ids = torch.randint(0, 151655, (1, 6), generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        assert (teacher.llm(ids, last_only=False)[0] - reference(ids).logits).abs().max() < 1e-4
    assert torch.equal(teacher.mlp1[1].weight, weights["mlp1.1.weight"])

    wrong = json.loads((folder / "config.json").read_text())
    wrong["vision_config"]["num_hidden_layers"] = 24
    (folder / "config.json").write_text(json.dumps(wrong))
    with pytest.raises(SourceConfigMismatchError, match=r"vision_config.num_hidden_layers = 24 vs vision.depth = 2"):
        import_weights(folder, tmp_path / "x.pt", profile="simlingo-tiny")
