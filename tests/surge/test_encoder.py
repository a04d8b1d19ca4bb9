"""DINOv2 encoder: DINOv2's key names load, the ViT computes what DINOv2 computes, projections sum."""

from __future__ import annotations

import importlib.util
import math
import os
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from surge.models.encoder import IMAGENET_MEAN, IMAGENET_STD, DINOv2Encoder, token_grid
from surge.models.vit import VIT_CONFIGS, DinoVisionTransformer, ViTConfig, remap_dinov2_state_dict

TINY_VIT = {"embed_dim": 24, "depth": 3, "num_heads": 2, "img_size": 70}


def tiny_encoder(**overrides) -> DINOv2Encoder:
    return DINOv2Encoder(**{"backbone": TINY_VIT, "intermediate_layers": 2, "dim_out": 16, **overrides})


@pytest.mark.parametrize("tokens, aspect, expected", [(1024, 1.0, (32, 32)), (2802, 4 / 3, (45, 61)), (1024, 0.5, (45, 22))])
def test_token_grid_follows_the_budget_rule(tokens, aspect, expected):
    assert token_grid(tokens, aspect) == expected
    assert token_grid(tokens, aspect) == (int(math.sqrt(tokens / aspect)), int(math.sqrt(tokens * aspect)))


def test_named_backbones_have_dinov2_shapes():
    widths = {name: (cfg.embed_dim, cfg.depth, cfg.num_heads) for name, cfg in VIT_CONFIGS.items() if not name.endswith("reg")}
    assert widths == {"dinov2_vits14": (384, 12, 6), "dinov2_vitb14": (768, 12, 12),
                      "dinov2_vitl14": (1024, 24, 16), "dinov2_vitg14": (1536, 40, 24)}
    with torch.device("meta"):
        large = DinoVisionTransformer(VIT_CONFIGS["dinov2_vitl14"])
        giant = DinoVisionTransformer(VIT_CONFIGS["dinov2_vitg14"])
    assert large.pos_embed.shape == (1, 37 * 37 + 1, 1024)
    assert sum(p.numel() for p in large.parameters()) == 304_368_640 - 1024  # DINOv2 ViT-L/14 (304,368,640) less its mask token
    assert giant.blocks[0].mlp.w12.weight.shape == (2 * 4096, 1536)


def dinov2_style_state_dict(model: DinoVisionTransformer, chunks: int = 0) -> dict[str, torch.Tensor]:
    """The model's weights under DINOv2's release naming: a mask token, optionally chunked blocks."""
    state = {"mask_token": torch.zeros(1, model.config.embed_dim)}
    per_chunk = math.ceil(len(model.blocks) / chunks) if chunks else None
    for key, value in model.state_dict().items():
        if chunks and key.startswith("blocks."):
            index = int(key.split(".")[1])
            key = f"blocks.{index // per_chunk}.{key[len('blocks.'):]}"
        state[key] = value.clone()
    return state


@pytest.mark.parametrize("chunks", [0, 2])
def test_dinov2_release_format_loads_strictly(tmp_path, chunks):
    source = DinoVisionTransformer(ViTConfig(**TINY_VIT))
    path = tmp_path / "dinov2_tiny_pretrain.pth"
    torch.save(dinov2_style_state_dict(source, chunks), path)
    encoder = tiny_encoder(pretrained=True, weights=str(path))
    for key, value in source.state_dict().items():
        assert torch.equal(encoder.backbone.state_dict()[key], value), key


def test_dinov2_core_names_and_prefixes_map():
    state = {"backbone.blocks.0.ls1.gamma": torch.ones(2), "module.cls_token": torch.zeros(1), "mask_token": torch.zeros(1),
             "blocks.1.3.attn.qkv.weight": torch.zeros(1)}
    assert set(remap_dinov2_state_dict(state)) == {"blocks.0.ls1.gamma", "cls_token", "blocks.3.attn.qkv.weight"}


def test_wrong_backbone_weights_name_the_problem(tmp_path):
    path = tmp_path / "other.pth"
    torch.save({"pos_embed": torch.zeros(1, 5, 24)}, path)
    with pytest.raises(ValueError, match=r"other\.pth.*missing"):
        tiny_encoder(pretrained=True, weights=str(path))
    with pytest.raises(ValueError, match="nothing is downloaded"):
        tiny_encoder(pretrained=True)
    with pytest.raises(FileNotFoundError, match="absent.pth"):
        tiny_encoder(pretrained=True, weights=str(tmp_path / "absent.pth"))


def reference_vit_layers(vit: DinoVisionTransformer, image: torch.Tensor, take: list[int]):
    """DINOv2's forward written out in float64 with explicit softmax attention (independent of ours)."""
    vit = vit.double()
    cfg = vit.config
    b, _, h, w = image.shape
    rows, cols = h // cfg.patch_size, w // cfg.patch_size
    x = F.conv2d(image, vit.patch_embed.proj.weight, vit.patch_embed.proj.bias, stride=cfg.patch_size)
    x = x.flatten(2).transpose(1, 2)
    side = int(math.sqrt(vit.pos_embed.shape[1] - 1))
    grid = vit.pos_embed[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
    if (rows, cols) != (side, side):
        grid = F.interpolate(grid, scale_factor=((rows + 0.1) / side, (cols + 0.1) / side), mode="bicubic")
    pos = torch.cat([vit.pos_embed[:, :1], grid.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)], 1)
    x = torch.cat([vit.cls_token.expand(b, -1, -1), x], 1) + pos
    outputs = []
    for index, block in enumerate(vit.blocks):
        y = F.layer_norm(x, (x.shape[-1],), block.norm1.weight, block.norm1.bias, 1e-6)
        qkv = y @ block.attn.qkv.weight.T + block.attn.qkv.bias
        q, k, v = qkv.reshape(b, -1, 3, cfg.num_heads, cfg.embed_dim // cfg.num_heads).permute(2, 0, 3, 1, 4)
        attn = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), -1) @ v
        attn = attn.transpose(1, 2).reshape(b, -1, cfg.embed_dim) @ block.attn.proj.weight.T + block.attn.proj.bias
        x = x + block.ls1.gamma * attn
        y = F.layer_norm(x, (x.shape[-1],), block.norm2.weight, block.norm2.bias, 1e-6)
        y = F.gelu(y @ block.mlp.fc1.weight.T + block.mlp.fc1.bias) @ block.mlp.fc2.weight.T + block.mlp.fc2.bias
        x = x + block.ls2.gamma * y
        if index in take:
            normed = F.layer_norm(x, (x.shape[-1],), vit.norm.weight, vit.norm.bias, 1e-6)
            outputs.append(normed[:, 1:].reshape(b, rows, cols, -1).permute(0, 3, 1, 2))
    return outputs


def randomize_(module):
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0, 0.2)


@pytest.mark.parametrize("rows, cols", [(5, 5), (3, 7)])
def test_encoder_is_resize_normalise_vit_project_sum(rows, cols):
    encoder = tiny_encoder().double()
    randomize_(encoder)
    image = torch.rand(2, 3, 45, 61, dtype=torch.float64)
    features = encoder(image, rows, cols)
    assert features.shape == (2, 16, rows, cols)

    resized = F.interpolate(image, (rows * 14, cols * 14), mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float64).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float64).view(1, 3, 1, 1)
    layers = reference_vit_layers(encoder.backbone, (resized - mean) / std, take=[1, 2])
    expected = sum(F.conv2d(layer, proj.weight, proj.bias) for layer, proj in zip(layers, encoder.output_projections))
    # DINOv2 resizes the position embedding in float32 (its .float()), hence not float64-tight.
    torch.testing.assert_close(features, expected, rtol=1e-6, atol=1e-6 * expected.abs().max().item())


def test_listed_intermediate_layers_and_no_reduction():
    encoder = tiny_encoder(intermediate_layers=[0, 2], reduction=None, dim_out=[8, None])
    features = encoder(torch.rand(1, 3, 28, 28), 2, 3)
    assert [f.shape for f in features] == [(1, 8, 2, 3), (1, 24, 2, 3)]
    with pytest.raises(ValueError, match=r"intermediate_layers\[0\] must be a block index of this 3-block ViT"):
        tiny_encoder(intermediate_layers=[5])


def test_bfloat16_autocast_option():
    encoder = tiny_encoder(autocast_dtype="bfloat16")
    image = torch.rand(1, 3, 56, 56)
    low = encoder(image, 4, 4)
    assert low.dtype == torch.bfloat16
    encoder.autocast_dtype = None
    full = encoder(image, 4, 4)
    assert full.dtype == torch.float32
    torch.testing.assert_close(low.float(), full, rtol=0.05, atol=0.05 * full.abs().max().item())


def test_frozen_backbone_gets_no_gradient():
    encoder = tiny_encoder(frozen=True)
    encoder.train()
    assert not encoder.backbone.training
    encoder(torch.rand(1, 3, 28, 28), 2, 2).sum().backward()
    assert all(p.grad is None for p in encoder.backbone.parameters())
    assert all(p.grad is not None for p in encoder.output_projections.parameters())


def test_upstream_dinov2_if_available():
    """Optional: SURGE_DINOV2_SRC pointing at a facebookresearch/dinov2 checkout compares the real thing."""
    source = os.environ.get("SURGE_DINOV2_SRC")
    if not source:
        pytest.skip("set SURGE_DINOV2_SRC to a facebookresearch/dinov2 checkout to compare with upstream")
    sys.path.insert(0, source)
    try:
        from dinov2.models.vision_transformer import vit_small
    finally:
        sys.path.remove(source)
    upstream = vit_small(patch_size=14, img_size=518, init_values=1.0, block_chunks=0).eval()
    randomize_(upstream)
    ours = DinoVisionTransformer(VIT_CONFIGS["dinov2_vits14"]).eval()
    ours.load_state_dict(remap_dinov2_state_dict(upstream.state_dict()), strict=True)
    image = torch.randn(1, 3, 14 * 9, 14 * 13)
    with torch.no_grad():
        expected = upstream.get_intermediate_layers(image, n=4, reshape=True, return_class_token=True)
        actual = ours.get_intermediate_layers(image, 4)
    for (e, ec), (a, ac) in zip(expected, actual):
        torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(ac, ec, rtol=1e-5, atol=1e-5)


def test_grad_checkpointing_recomputes_the_vit_blocks_and_changes_no_number():
    from surge.models.vit import Block

    torch.manual_seed(0)
    encoder = tiny_encoder()
    image = torch.rand(2, 3, 56, 70)
    calls = []
    for module in encoder.modules():
        if isinstance(module, Block):
            forward = module.forward
            module.forward = lambda *args, _forward=forward: (calls.append(1), _forward(*args))[1]

    def step():
        calls.clear()
        encoder.zero_grad()
        encoder(image, 4, 5).square().sum().backward()
        return [p.grad.clone() for p in encoder.parameters() if p.grad is not None], len(calls)

    plain, plain_calls = step()
    encoder.backbone.set_grad_checkpointing()
    checkpointed, checkpointed_calls = step()
    assert (plain_calls, checkpointed_calls) == (3, 6)  # TINY_VIT has 3 blocks, each run again in the backward
    assert len(plain) == len(checkpointed) and all(torch.equal(a, b) for a, b in zip(plain, checkpointed))
