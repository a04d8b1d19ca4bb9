"""ConvStack-L: same interface and shapes as NAD; its block is the residual ReLU-conv-ReLU-conv."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from surge.models.convstack import ConvStackL, ResidualConvBlock
from surge.models.nad import NAD

KWARGS = dict(dim_in=[12, 2, 2], dim_out=[None, 5, 3], embed_dim=[16, 8, 8], depth=[2, 1, 1])


def features(batch, rows, cols):
    return [torch.randn(batch, 12, rows, cols), torch.randn(batch, 2, rows * 2, cols * 2), torch.randn(batch, 2, rows * 4, cols * 4)]


def test_same_inputs_give_the_same_output_shapes_as_nad():
    nad = NAD(**KWARGS, head_dim=4, kernel_size=3, attention_backend="torch")
    conv = ConvStackL(**KWARGS)
    inputs = features(2, 4, 7)
    with torch.no_grad():
        a, b = nad(inputs), conv(inputs)
    assert [None if x is None else x.shape for x in a] == [None if x is None else x.shape for x in b]
    assert b[2].shape == (2, 3, 16, 28)


def test_residual_block_is_relu_conv_relu_conv_plus_skip():
    block = ResidualConvBlock(6).double()
    x = torch.randn(2, 6, 5, 9, dtype=torch.float64)
    expected = x + F.conv2d(F.relu(F.conv2d(F.relu(x), block.conv1.weight, block.conv1.bias, padding=1)),
                            block.conv2.weight, block.conv2.bias, padding=1)
    torch.testing.assert_close(block(x), expected)
    assert not any(isinstance(m, (torch.nn.BatchNorm2d, torch.nn.GroupNorm, torch.nn.LayerNorm)) for m in block.modules())


def test_stage_structure_and_upsampling_match_nad():
    conv = ConvStackL(dim_in=[1026, 2, 2, 2, 2], dim_out=[None] * 4 + [3])
    assert [len(s.blocks) for s in conv.stages] == [3] * 5
    assert [s.blocks[0].conv1.in_channels for s in conv.stages] == [1024, 512, 256, 128, 64]
    assert [s.upsample.resample.kernel_size for s in conv.stages[:4]] == [(2, 2)] * 4
    assert [s.upsample.refine.kernel_size for s in conv.stages[:4]] == [(3, 3)] * 4


def test_gradients_reach_every_parameter():
    conv = ConvStackL(**KWARGS)
    out = conv(features(1, 3, 3))
    (out[1].square().mean() + out[2].square().mean()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in conv.parameters())


def test_second_relu_of_a_block_is_in_place_and_the_first_keeps_the_residual():
    from tests.surge.test_nad import activation_storage_reuse

    block = ResidualConvBlock(6)
    assert activation_storage_reuse(block, torch.randn(1, 6, 5, 7)) == [False, True]
