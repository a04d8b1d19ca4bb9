"""DPTHead: the reassembled pyramid's sizes at odd token grids, the output at 16x the grid, and the
fusion block against its definition."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from surge.models.dpt import DPTHead, FusionBlock
from tests.surge.threads import one_thread  # noqa: F401  (autouse)


@pytest.mark.parametrize("rows, cols", [(3, 5), (4, 7), (1, 1)])
def test_output_is_16x_the_token_grid_at_any_grid(rows, cols):
    head = DPTHead(dim_in=9, features=6, out_channels=[4, 5, 6, 7], head_hidden=5)
    out = head.forward_channels_last([torch.randn(2, rows, cols, 9)])
    assert len(out) == 1 and out[0].shape == (2, 16 * rows, 16 * cols, 3)


def test_pyramid_levels_are_4x_2x_1x_and_half_the_grid():
    head = DPTHead(dim_in=9, features=6, out_channels=[4, 5, 6, 7])
    sizes = [tuple(resize(torch.randn(1, c, 5, 7)).shape[-2:]) for resize, c in zip(head.resize_layers, [4, 5, 6, 7])]
    assert sizes == [(20, 28), (10, 14), (5, 7), (3, 4)]


def test_fusion_block_is_skip_unit_plus_path_then_unit_resize_and_1x1():
    block = FusionBlock(4, with_skip=True).double()
    x, skip = torch.randn(2, 4, 3, 5, dtype=torch.float64), torch.randn(2, 4, 3, 5, dtype=torch.float64)

    def unit(u, t):
        return t + F.conv2d(F.relu(F.conv2d(F.relu(t), u.conv1.weight, u.conv1.bias, padding=1)), u.conv2.weight, u.conv2.bias, padding=1)

    fused = unit(block.unit, x + unit(block.skip_unit, skip))
    expected = F.conv2d(F.interpolate(fused, size=(7, 9), mode="bilinear", align_corners=True), block.out_conv.weight, block.out_conv.bias)
    torch.testing.assert_close(block(x, skip, (7, 9)), expected)


def test_grad_checkpointing_changes_no_number_and_reaches_every_parameter():
    head = DPTHead(dim_in=9, features=6, out_channels=[4, 5, 6, 7]).double()
    x = [torch.randn(1, 3, 4, 9, dtype=torch.float64)]
    plain = head.forward_channels_last(x)[0]
    plain.square().mean().backward()
    grads = [p.grad.clone() for p in head.parameters()]
    assert all(torch.isfinite(g).all() for g in grads)
    head.zero_grad()
    again = head.set_grad_checkpointing(True).forward_channels_last(x)[0]
    again.square().mean().backward()
    assert torch.equal(plain, again) and all(torch.equal(g, p.grad) for g, p in zip(grads, head.parameters()))


def test_bad_widths_are_refused_by_name():
    with pytest.raises(ValueError, match="out_channels"):
        DPTHead(dim_in=9, out_channels=[4, 5, 6])
