"""SurGe: forward shapes and inputs, infer outputs and units, checkpoints and their errors."""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors.torch import load_file, save_file

from surge import CheckpointError, SurGe
from surge.geometry import depth_to_points, normalized_view_plane_uv
from surge.models.configs import surge_config, tiny_config
from surge.models.encoder import token_grid


def tiny_model(decoder: str = "NAD") -> SurGe:
    model = SurGe.from_config(tiny_config(decoder)).eval()
    if decoder == "NAD":
        model.points_head.set_attention(backend="torch")
    return model


@pytest.mark.parametrize("decoder", ["NAD", "ConvStackL"])
@pytest.mark.parametrize("height, width, tokens", [(40, 56, 24), (50, 30, 20)])
def test_forward_shapes(decoder, height, width, tokens):
    model = tiny_model(decoder)
    image = torch.rand(2, 3, height, width)
    with torch.no_grad():
        points = model(image, tokens)["points"]
        native = model(image, tokens, resize_output=False)["points"]
    rows, cols = token_grid(tokens, width / height)
    assert points.shape == (2, height, width, 3) and points.dtype == torch.float32
    assert native.shape == (2, 16 * rows, 16 * cols, 3)
    assert (points[..., 2] > 0).all()  # exp remap


def test_decoder_inputs_are_features_plus_image_aspect_uv():
    model = tiny_model()
    image = torch.rand(1, 3, 30, 70)
    features = model.decoder_features(image, 20)
    rows, cols = token_grid(20, 70 / 30)
    assert features[0].shape == (1, rows, cols, 16 + 2)
    for level, feature in enumerate(features):
        expected = normalized_view_plane_uv(cols * 2**level, rows * 2**level, aspect_ratio=70 / 30)
        assert torch.equal(feature[0, ..., -2:], expected)
    assert [f.shape[-1] for f in features[1:]] == [2, 2, 2, 2]


def test_points_are_remapped_after_resizing():
    model = tiny_model()
    image = torch.rand(1, 3, 40, 40)
    with torch.no_grad():
        model.remap_output = "linear"
        raw = model(image, 16)["points"]
        model.remap_output = "exp"
        points = model(image, 16)["points"]
    z = torch.exp(raw[..., 2:])
    torch.testing.assert_close(points, torch.cat([raw[..., :2] * z, z], -1))


def test_decoder_runs_in_float32_under_autocast():
    model = tiny_model()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        points = model(torch.rand(1, 3, 28, 28), 16)["points"]
    assert points.dtype == torch.float32


def test_infer_outputs_shapes_dtypes_and_units():
    model = tiny_model()
    image = torch.rand(2, 3, 36, 48)
    result = model.infer(image, num_tokens="min")
    assert set(result) == {"points", "depth", "intrinsics", "mask"}
    assert result["points"].shape == (2, 36, 48, 3) and result["points"].dtype == torch.float32
    assert result["depth"].shape == (2, 36, 48) and result["depth"].dtype == torch.float32
    assert result["intrinsics"].shape == (2, 3, 3) and result["intrinsics"].dtype == torch.float32
    assert result["mask"].shape == (2, 36, 48) and result["mask"].dtype == torch.bool
    K = result["intrinsics"]
    assert torch.equal(K[:, :2, 2], torch.full((2, 2), 0.5)) and torch.equal(K[:, 2], torch.tensor([[0.0, 0, 1]] * 2))
    # square pixels: fx (image widths) * W == fy (image heights) * H
    torch.testing.assert_close(K[:, 0, 0] * 48, K[:, 1, 1] * 36)
    # force_projection: the points are exactly the unprojected depth
    torch.testing.assert_close(result["points"], depth_to_points(result["depth"].double(), K.double()).float())
    torch.testing.assert_close(result["points"][..., 2], result["depth"])
    assert torch.equal(result["mask"], result["depth"] > 0)


def test_infer_with_known_fov_and_unbatched_image():
    model = tiny_model()
    result = model.infer(torch.rand(3, 32, 40), num_tokens=16, fov_x=60.0)
    assert result["points"].shape == (32, 40, 3) and result["intrinsics"].shape == (3, 3)
    fov_x = 2 * math.atan(0.5 / result["intrinsics"][0, 0].item())
    assert math.isclose(math.degrees(fov_x), 60.0, rel_tol=1e-5)


def test_infer_matches_forward_plus_recovery():
    """Without reprojection infer's points are the forward's, shifted along z."""
    model = tiny_model()
    image = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        raw = model(image, 16)["points"]
    result = model.infer(image, num_tokens=16, force_projection=False)
    shift = result["points"][..., 2] - raw[..., 2]
    torch.testing.assert_close(shift, shift.flatten()[0].expand_as(shift), rtol=0, atol=1e-5)
    torch.testing.assert_close(result["points"][..., :2], raw[..., :2])


def test_save_and_load_round_trip(tmp_path):
    model = tiny_model()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    model.save_pretrained(tmp_path / "ckpt")
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["config.json", "model.safetensors"]
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert config["encoder"]["type"] == "DINOv2Encoder" and config["points_head"]["type"] == "NAD"
    loaded = SurGe.from_pretrained(tmp_path / "ckpt").eval()
    loaded.points_head.set_attention(backend="torch")
    image = torch.rand(1, 3, 30, 30)
    with torch.no_grad():
        torch.testing.assert_close(loaded(image, 16)["points"], model(image, 16)["points"], rtol=0, atol=0)
    assert set(load_file(str(tmp_path / "ckpt" / "model.safetensors"))) == set(model.state_dict())


def test_released_layout_keys():
    with torch.device("meta"):
        model = SurGe.from_config(surge_config())
    keys = model.state_dict()
    assert {"encoder.image_mean", "encoder.image_std", "encoder.backbone.pos_embed", "encoder.output_projections.3.weight",
            "points_head.stages.0.input_projection.weight", "points_head.stages.4.output_projection.weight"} <= set(keys)
    assert keys["points_head.stages.0.input_projection.weight"].shape == (1024, 1026)
    assert keys["encoder.output_projections.0.weight"].shape == (1024, 1024, 1, 1)


@pytest.fixture
def checkpoint(tmp_path):
    return tiny_model().save_pretrained(tmp_path / "ckpt")


def test_missing_checkpoint_names_the_file(tmp_path):
    with pytest.raises(CheckpointError, match=r"nowhere[/\\]config\.json.*not found"):
        SurGe.from_pretrained(tmp_path / "nowhere")


def test_missing_key_names_file_and_key(checkpoint):
    path = checkpoint / "model.safetensors"
    state = load_file(str(path))
    del state["points_head.stages.1.blocks.0.attn.qkv.bias"]
    save_file(state, str(path))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: missing key 'points_head\.stages\.1\.blocks\.0\.attn\.qkv\.bias'"):
        SurGe.from_pretrained(checkpoint)


def test_unexpected_key_names_it(checkpoint):
    path = checkpoint / "model.safetensors"
    state = load_file(str(path))
    state["points_head.extra.weight"] = torch.zeros(2)
    save_file(state, str(path))
    with pytest.raises(CheckpointError, match=r"unexpected key 'points_head\.extra\.weight'"):
        SurGe.from_pretrained(checkpoint)
    assert SurGe.from_pretrained(checkpoint, strict=False) is not None


def test_wrong_shape_names_file_and_key(checkpoint):
    path = checkpoint / "model.safetensors"
    state = load_file(str(path))
    state["encoder.output_projections.0.bias"] = torch.zeros(7)
    save_file(state, str(path))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: key 'encoder\.output_projections\.0\.bias' has shape \(7,\)"):
        SurGe.from_pretrained(checkpoint)


def test_truncated_weights_name_the_file(checkpoint):
    path = checkpoint / "model.safetensors"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"model\.safetensors: not a readable safetensors file"):
        SurGe.from_pretrained(checkpoint)


def test_broken_config_names_the_file(checkpoint):
    (checkpoint / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"config\.json: not a readable JSON config"):
        SurGe.from_pretrained(checkpoint)
    (checkpoint / "config.json").write_text(json.dumps({"encoder": {"type": "NoSuchEncoder"}}))
    with pytest.raises(CheckpointError, match=r"config\.json: cannot build the model"):
        SurGe.from_pretrained(checkpoint)


def test_bad_inputs_are_named():
    model = tiny_model()
    with pytest.raises(ValueError, match="image must be"):
        model(torch.rand(1, 4, 28, 28), 16)
    with pytest.raises(ValueError, match="num_tokens"):
        model.infer(torch.rand(1, 3, 28, 28), num_tokens="most")


@pytest.mark.parametrize("tokens, error, message", [
    (16.0, TypeError, "num_tokens must be an int, got 16.0"), (True, TypeError, "num_tokens must be an int, got True"),
    ("max", TypeError, "num_tokens must be an int, got 'max'"), (0, ValueError, "num_tokens must be an int >= 1, got 0"),
])
def test_forward_refuses_a_token_budget_that_is_not_an_int_of_at_least_one(tokens, error, message):
    with pytest.raises(error, match=message):
        tiny_model()(torch.rand(1, 3, 28, 28), tokens)


def test_forward_names_the_smallest_budget_whose_grid_holds_the_decoders_window():
    height, width = (int(v) for v in torch.randint(8, 80, (2,)))
    expected = next(n for n in range(1, 10_000) if min(token_grid(n, width / height)) >= 3)  # k = 3 in tiny_config
    model = tiny_model()
    with pytest.raises(ValueError, match=rf"num_tokens={expected - 1} gives a \d+ x \d+ token grid .*needs at least 3 x 3: "
                                         rf"num_tokens must be >= {expected} for this image"):
        model(torch.rand(1, 3, height, width), expected - 1)
    assert model(torch.rand(1, 3, height, width), expected)["points"].shape == (1, height, width, 3)


@pytest.mark.parametrize("shape", [(0, 3, 28, 28), (1, 3, 0, 28), (1, 3, 28, 0)])
def test_forward_refuses_an_empty_batch_or_image(shape):
    with pytest.raises(ValueError, match=r"image must hold at least one image of at least 1 x 1 pixels .*got shape"):
        tiny_model()(torch.rand(shape), 16)


def test_forward_flags_must_be_bools():
    with pytest.raises(TypeError, match="resize_output must be a bool"):
        tiny_model()(torch.rand(1, 3, 28, 28), 16, resize_output="no")
