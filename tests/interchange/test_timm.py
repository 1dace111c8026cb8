"""timm EVA-02 files (.safetensors, .pth) through `rtvla-edge import` into a student's vision encoder,
against timm's own `Eva` run at the student's resolution (its own position-embedding resampling)."""

from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

from rtvla_edge.cli import main
from rtvla_edge.core.errors import SourceConfigMismatchError, SourceFormatError
from rtvla_edge.interchange import import_weights
from rtvla_edge.models.checkpoint import init_checkpoint, load_checkpoint
from tests.interchange.tiny import STUDENT_BASE
from tests.models.timm_without_torchvision import import_timm_eva

Eva = import_timm_eva()
pytestmark = pytest.mark.skipif(Eva is None, reason="timm is not installed (pip install --no-deps timm)")
PROFILE = STUDENT_BASE.format(name="tiny-eva-student", vocab=64, tie="true", hidden=32, layers=1, heads=4,
                              kv_heads=2, ffn=64, theta=10000.0, eps=1e-6, bias="false",
                              language="[model.language]\nprompt_ids = [1, 2, 3]\nstop_ids = [0]")


@pytest.fixture(scope="module")
def timm_eva():
    """An EVA-02 at its 224 px pre-training grid (16 x 16) with a classifier, as timm publishes them
    (average pooling: the final LayerNorm is `fc_norm`, applied after pooling)."""
    torch.manual_seed(0)
    model = Eva(img_size=224, patch_size=14, embed_dim=32, depth=1, num_heads=2, mlp_ratio=4 * 2 / 3,
                qkv_fused=True, swiglu_mlp=True, use_rot_pos_emb=True, ref_feat_shape=(16, 16), num_classes=10,
                dynamic_img_size=True).eval()
    with torch.no_grad():  # timm zero-initialises biases and embeddings; make every parameter count
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return model


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("timm")
    (root / "student.toml").write_text(PROFILE)
    init_checkpoint(str(root / "student.toml"), root / "base.pt", seed=3)
    return root


@pytest.mark.parametrize("suffix", [".safetensors", ".pth"])
def test_timm_file_into_a_student_matches_timm_at_the_student_grid(timm_eva, base, suffix, tmp_path):
    source = tmp_path / f"eva02{suffix}"
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in timm_eva.state_dict().items()}, source)
    else:
        torch.save(timm_eva.state_dict(), source)
    out = tmp_path / "student.pt"
    result = CliRunner().invoke(main, ["import", str(source), "-o", str(out), "--into", str(base / "base.pt"), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["format"] == "timm-eva02" and report["imported"] == ["vision"]
    assert report["dropped"] == {"head.weight": "classifier head (the student uses patch tokens)",
                                 "head.bias": "classifier head (the student uses patch tokens)"}
    total = len(timm_eva.state_dict())
    assert report["tensors"] == {"source": total, "used": total - 2, "dropped": 2}

    student, base_model = load_checkpoint(out).model, load_checkpoint(base / "base.pt").model
    image = torch.randn(2, 3, 28, 56)  # the student's 2 x 4 grid
    with torch.no_grad():
        # timm at the student's grid (dynamic_img_size: its own pos_embed resampling); with average
        # pooling its token norm is fc_norm, which the student applies per token.
        expected = timm_eva.fc_norm(timm_eva.forward_features(image))[:, 1:]
        found = student.vision(image)
    torch.testing.assert_close(found, expected, atol=1e-5, rtol=1e-5)
    for name, tensor in base_model.state_dict().items():  # everything but the vision kept from --into
        if not name.startswith("vision."):
            assert torch.equal(student.state_dict()[name], tensor), name


def test_seeded_parts_stay_recorded_through_into(timm_eva, base, tmp_path):
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in timm_eva.state_dict().items()}, tmp_path / "eva.safetensors")
    result = import_weights(tmp_path / "eva.safetensors", tmp_path / "s.pt", into=base / "base.pt")
    # base.pt is a seeded init checkpoint: its other parts remain seeded, and say so.
    assert result.seeded == ["driving", "resampler", "decoder"] and result.kept == []
    assert result.metadata["trained"] is False and result.metadata["import"]["partly_initialised"]


def test_width_mismatch_names_both_values(timm_eva, tmp_path):
    torch.save(timm_eva.state_dict(), tmp_path / "eva.pth")
    with pytest.raises(SourceConfigMismatchError, match=r"cls_token width = 32 vs vision.width = 64"):
        import_weights(tmp_path / "eva.pth", tmp_path / "x.pt", profile="rtvla-tiny")


def test_a_file_that_is_neither_timm_nor_simlingo(tmp_path):
    torch.save({"encoder.weight": torch.zeros(2, 2)}, tmp_path / "other.pth")
    with pytest.raises(SourceFormatError, match=r"other.pth: 1 tensors, but neither a timm EVA-02"):
        import_weights(tmp_path / "other.pth", tmp_path / "x.pt")
