"""The SimLingo-shaped teacher: shapes, InternVL's pixel shuffle, prompt ids, KV-cached explain."""

from pathlib import Path

import pytest
import torch

from rtvla_edge.core.errors import ConfigError
from rtvla_edge.core.profiles import load_profile
from rtvla_edge.models import build_model
from rtvla_edge.models.teacher import DRIVING_PROMPT_IDS, WAYPOINTS_IDS, pixel_shuffle, speed_text_ids

TOKENIZER = Path("/work/shared/data/qwen2-tokenizer.json")


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return build_model(load_profile("simlingo-tiny").config)


def test_forward_shapes_and_dtypes(tiny):
    out = tiny(**tiny.example_inputs(batch=2))
    assert set(out) == {"path", "speed_waypoints"}
    assert out["path"].shape == (2, 20, 2) and out["speed_waypoints"].shape == (2, 10, 2)
    for value in out.values():
        assert value.dtype == torch.float32 and torch.isfinite(value).all()
    assert not torch.equal(out["path"][0], out["path"][1]), "the two samples' inputs must matter"


def test_waypoints_are_cumulative_steps(tiny):
    query_hidden = torch.randn(2, 30, tiny.cfg.llm.transformer.hidden)
    out = tiny.waypoints(query_hidden)
    steps = tiny.route_head(query_hidden[:, :20])
    torch.testing.assert_close(out["path"][:, 0], steps[:, 0])
    torch.testing.assert_close(out["path"].diff(dim=1), steps[:, 1:], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out["speed_waypoints"][:, -1], tiny.speed_wps_head(query_hidden[:, 20:]).sum(1))


def test_image_embeds_shape(tiny):
    embeds = tiny.image_embeds(tiny.example_inputs(batch=3)["image"])
    # 56 px tiles -> 4x4 patches -> 2x2 tokens after the shuffle, two tiles, hidden 32.
    assert tiny.tokens_per_tile == 4
    assert embeds.shape == (3, 2 * 4, 32)


def test_tiles_are_cut_left_to_right(tiny):
    image = tiny.example_inputs(batch=1)["image"]
    left, right = image[:, :, :56], image[:, :, 56:]
    swapped = torch.cat([right, left], dim=2)
    a, b = tiny.image_embeds(image), tiny.image_embeds(swapped)
    torch.testing.assert_close(a[:, :4], b[:, 4:])
    torch.testing.assert_close(a[:, 4:], b[:, :4])


def test_pixel_shuffle_matches_internvl_order():
    # 4x4 grid of single-channel tokens numbered row-major.
    x = torch.arange(16.0).reshape(1, 4, 4, 1)
    out = pixel_shuffle(x, 0.5)
    expected = torch.tensor([[[[0.0, 1, 4, 5], [2, 3, 6, 7]], [[8, 9, 12, 13], [10, 11, 14, 15]]]])
    assert torch.equal(out, expected)
    # Channels stay together within each of the four grid cells.
    x2 = torch.arange(32.0).reshape(1, 4, 4, 2)
    assert pixel_shuffle(x2, 0.5)[0, 0, 1].tolist() == [4, 5, 6, 7, 12, 13, 14, 15]


def test_explain_kv_cache_equals_recompute(tiny):
    inputs = tiny.example_inputs(batch=2, seed=3)
    plain, wps_plain = tiny.explain(**inputs, max_new_tokens=8, use_cache=False, return_logits=True)
    cached, wps_cached = tiny.explain(**inputs, max_new_tokens=8, use_cache=True, return_logits=True)
    assert plain.tokens.shape == (2, 8), "generation stopped early: the comparison would cover too few steps"
    assert torch.equal(plain.tokens, cached.tokens)
    torch.testing.assert_close(cached.step_logits, plain.step_logits, atol=1e-5, rtol=0)
    for key in ("path", "speed_waypoints"):
        torch.testing.assert_close(wps_cached[key], wps_plain[key], atol=1e-5, rtol=0)
    # The waypoint pass must see the commentary: other tokens give other waypoints.
    assert not torch.allclose(wps_plain["path"], tiny(**inputs)["path"])


def test_speed_text_ids_decode():
    from tokenizers import Tokenizer  # the test side only: the product hard-codes its ids

    tok = Tokenizer.from_file(str(TOKENIZER))
    one = speed_text_ids(torch.tensor([[5.3]]))
    assert tok.decode(one[0].tolist()) == "Current speed: 5.3 m/s."
    assert one[0].tolist() == tok.encode("Current speed: 5.3 m/s.").ids
    batch = speed_text_ids(torch.tensor([[5.3], [12.34], [0.0], [3.96]]))
    assert batch.shape == (4, 11)
    assert [tok.decode(row) for row in batch.tolist()] == [
        "Current speed: 05.3 m/s.", "Current speed: 12.3 m/s.", "Current speed: 00.0 m/s.", "Current speed: 04.0 m/s.",
    ]
    assert speed_text_ids(torch.tensor([[5.3]]), int_digits=3).shape == (1, 12)
    assert tok.decode(list(DRIVING_PROMPT_IDS), skip_special_tokens=False) == (
        "<|im_start|>user\nPredict the waypoints.<|im_end|>\n<|im_start|>assistant\n"
    )
    assert tok.decode(list(WAYPOINTS_IDS)) == " Waypoints:"


@pytest.mark.parametrize("speed", [[[-1.0]], [[float("nan")]]])
def test_speed_text_rejects_bad_speed(speed):
    with pytest.raises(ValueError, match="speed"):
        speed_text_ids(torch.tensor(speed))


def test_speed_text_rejects_too_few_digits():
    with pytest.raises(ValueError, match="digit"):
        speed_text_ids(torch.tensor([[12.0]]), int_digits=1)


def test_wrong_image_size_is_a_clear_error(tiny):
    inputs = tiny.example_inputs()
    inputs["image"] = torch.zeros(1, 56, 56, 3, dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"expected uint8 \(B, 56, 112, 3\).*\(1, 56, 56, 3\)"):
        tiny(**inputs)
    inputs["image"] = torch.zeros(1, 56, 112, 3)
    with pytest.raises(ValueError, match="float32"):
        tiny(**inputs)


def test_inconsistent_tile_config_is_refused():
    import dataclasses

    cfg = load_profile("simlingo-tiny").config
    bad = dataclasses.replace(cfg, preprocess=dataclasses.replace(cfg.preprocess, resize_hw=(56, 168)))
    with pytest.raises(ConfigError, match="resize_hw"):
        build_model(bad)


def test_real_simlingo_parameter_count():
    cfg = load_profile("simlingo").config
    with torch.device("meta"):
        model = build_model(cfg)
        embeds = model.image_embeds(torch.zeros(1, 448, 896, 3, dtype=torch.uint8))
    assert embeds.shape == (1, 512, 896)
    parts = {"vision_model": 0, "mlp1": 0, "llm": 0, "driving (wp_encoder, queries, heads)": 0}
    for name, p in model.named_parameters():
        top = name.split(".")[0]
        parts[top if top in parts else "driving (wp_encoder, queries, heads)"] += p.numel()
    total = sum(parts.values())
    breakdown = ", ".join(f"{k} {v / 1e6:.2f}M" for k, v in parts.items())
    print(f"\nsimlingo parameters: {breakdown}, total {total / 1e6:.2f}M")
    # InternVL2-1B is 938.2M; Qwen2-0.5B with its untied 151655x896 head is 629.7M.
    assert abs(total - 938.2e6) / 938.2e6 < 0.01
    assert abs(parts["llm"] - 629.7e6) / 629.7e6 < 0.001
    # InternViT-300M: 24 x 12.60M blocks + 1.65M embeddings (= 938.2 - 629.7 - 4.5 for the projector).
    assert abs(parts["vision_model"] - 304.0e6) / 304.0e6 < 0.005
    assert abs(parts["mlp1"] - 4.48e6) / 4.48e6 < 0.01
