"""ViTHead: every token's output block is a pixel shuffle of its own 16 x 16 x 3 values; attention mixes
tokens globally; shapes at odd grids."""

from __future__ import annotations

import pytest
import torch

from surge.models.vit_head import ViTHead
from tests.surge.threads import one_thread  # noqa: F401  (autouse)


@pytest.mark.parametrize("rows, cols", [(2, 3), (5, 1)])
def test_output_is_16x_the_token_grid(rows, cols):
    head = ViTHead(dim_in=7, embed_dim=8, depth=1, num_heads=2)
    assert head.forward_channels_last([torch.randn(2, rows, cols, 7)])[0].shape == (2, 16 * rows, 16 * cols, 3)


def test_pixel_shuffle_puts_value_dy_dx_k_of_a_token_at_its_pixel():
    head = ViTHead(dim_in=7, embed_dim=8, depth=0, num_heads=2)
    with torch.no_grad():  # output channel c of every token is the constant c
        head.output_projection.weight.zero_()
        head.output_projection.bias.copy_(torch.arange(3 * 256, dtype=torch.float32))
    out = head.forward_channels_last([torch.randn(1, 2, 3, 7)])[0][0]
    i, j, dy, dx = 1, 2, 5, 11
    assert out[16 * i + dy, 16 * j + dx].tolist() == [(dy * 16 + dx) * 3 + k for k in range(3)]


def test_without_blocks_a_token_changes_only_its_own_pixels_and_with_blocks_all_of_them():
    x = torch.randn(1, 3, 4, 7)
    bumped = x.clone()
    bumped[0, 1, 2] += 1.0
    local = ViTHead(dim_in=7, embed_dim=8, depth=0, num_heads=2)
    changed = (local.forward_channels_last([bumped])[0] != local.forward_channels_last([x])[0]).any(-1)[0]
    expected = torch.zeros(48, 64, dtype=torch.bool)
    expected[16:32, 32:48] = True
    assert torch.equal(changed, expected)
    mixing = ViTHead(dim_in=7, embed_dim=8, depth=1, num_heads=2)
    assert (mixing.forward_channels_last([bumped])[0] != mixing.forward_channels_last([x])[0]).any(-1).all()


def test_heads_must_divide_the_width():
    with pytest.raises(ValueError, match="num_heads"):
        ViTHead(dim_in=7, embed_dim=10, num_heads=4)
