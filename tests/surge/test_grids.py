"""Alignment grids: both rules against loop-based re-statements, at the ratios where they differ."""

import numpy as np
import pytest
import torch

from tests.seeding import fresh_seed
from tests.surge.metric_reference import moge_cells, surge_cells
from surge.geometry.grids import grid_sources, masked_nearest_resize

REFERENCE = {"moge": moge_cells, "surge": surge_cells}


def random_mask(seed, shape, holes):
    g = torch.Generator().manual_seed(fresh_seed(seed))
    return torch.rand(shape, generator=g) > holes


def assert_matches_reference(mask, size, rule):
    source, valid = grid_sources(mask, size, rule)
    width = mask.shape[-1]
    for b, m in enumerate(mask.reshape(-1, *mask.shape[-2:])):
        expected = REFERENCE[rule](m.numpy(), *size)
        got_valid = valid.reshape(-1, size[0] * size[1])[b]
        got = source.reshape(-1, size[0] * size[1])[b]
        assert got_valid.tolist() == [c is not None for c in expected]
        assert [divmod(int(s), width) for s, v in zip(got, got_valid) if v] == [c for c in expected if c is not None]


@pytest.mark.parametrize("rule", ["moge", "surge"])
@pytest.mark.parametrize(
    "shape, size, holes",
    [
        ((2, 11, 14), (4, 4), 0.6),  # non-integer ratios, a batch
        ((40, 48), (64, 64), 0.3),  # smaller than the grid
        ((13, 9), (16, 16), 0.0),
        ((30, 45), (8, 16), 0.5),
        ((32, 16), (8, 4), 0.4),  # integer ratios
    ],
)
def test_rules_against_loops(rule, shape, size, holes):
    assert_matches_reference(random_mask(len(shape) + size[0], shape, holes), size, rule)


@pytest.mark.parametrize("rule", ["moge", "surge"])
def test_nyu_resolution_with_holes_against_loops(rule):
    # NYUv2's 480 x 640 onto MoGe's 64 x 64: ratios 7.5 and 10, windows of 8 x 10 pixels.
    assert_matches_reference(random_mask(1, (480, 640), 0.5), (64, 64), rule)


def test_rules_agree_at_integer_ratios_and_differ_at_others():
    mask = random_mask(2, (3, 96, 64), 0.5)
    (moge, moge_valid), (surge, surge_valid) = grid_sources(mask, (32, 16), "moge"), grid_sources(mask, (32, 16), "surge")
    assert torch.equal(moge_valid, surge_valid) and torch.equal(moge[moge_valid], surge[surge_valid])
    mask = random_mask(3, (480, 640), 0.7)
    (moge, moge_valid), (surge, surge_valid) = grid_sources(mask, (64, 64), "moge"), grid_sources(mask, (64, 64), "surge")
    differ = (moge_valid != surge_valid) | (moge_valid & (moge != surge))
    assert 0.01 < differ.double().mean() < 0.5
    # The cells own their pixels in "surge"; MoGe's windows overlap (rows 15, 30, ... lie in two), so
    # in a sparse map one pixel can serve two cells.
    sparse = random_mask(4, (480, 640), 0.98)
    (moge, moge_valid), (surge, surge_valid) = grid_sources(sparse, (64, 64), "moge"), grid_sources(sparse, (64, 64), "surge")
    assert surge[surge_valid].unique().numel() == int(surge_valid.sum())
    assert moge[moge_valid].unique().numel() < int(moge_valid.sum())


def test_moge_rule_repeats_pixels_of_a_small_map():
    # Every cell searches the one pixel at round(c - 1/2): a full 5 x 3 map fills all 8 x 8 cells.
    mask = torch.ones(5, 3, dtype=torch.bool)
    source, valid = grid_sources(mask, (8, 8), "moge")
    assert bool(valid.all())
    rows = [round((a + 0.5) * 5 / 8 - 0.5) for a in range(8)]
    cols = [round((b + 0.5) * 3 / 8 - 0.5) for b in range(8)]
    assert source.tolist() == [[i * 3 + j for j in cols] for i in rows]
    _, surge_valid = grid_sources(mask, (8, 8), "surge")
    assert int(surge_valid.sum()) == 15  # one cell per pixel, the rest empty


def test_resize_gathers_every_map_and_checks_arguments():
    mask = random_mask(4, (2, 23, 17), 0.4)
    g = torch.Generator().manual_seed(fresh_seed(5))
    points, ids = torch.randn(2, 23, 17, 3, generator=g), torch.randint(0, 9, (2, 23, 17), generator=g)
    for rule in ("moge", "surge"):
        (p, i), valid = masked_nearest_resize(points, ids, mask=mask, size=(8, 8), rule=rule)
        source, _ = grid_sources(mask, (8, 8), rule)
        flat = source.reshape(2, -1)
        assert torch.equal(p.reshape(2, -1, 3), torch.stack([points[b].reshape(-1, 3)[flat[b]] for b in range(2)]))
        assert torch.equal(i.reshape(2, -1), torch.stack([ids[b].reshape(-1)[flat[b]] for b in range(2)]))
        assert p.shape == (2, 8, 8, 3) and valid.shape == (2, 8, 8)
    with pytest.raises(ValueError, match="rule.*'moge', 'surge'.*'nearest'"):
        grid_sources(mask, (8, 8), "nearest")
    with pytest.raises(ValueError, match="size"):
        grid_sources(mask, (0, 8), "moge")
    empty, valid = grid_sources(torch.zeros(6, 7, dtype=torch.bool), (4, 4), "moge")
    assert not bool(valid.any())
    assert np.all(empty.numpy() >= 0)
