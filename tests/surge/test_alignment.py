"""ROE alignment against brute force (float64), closed forms, gradients and bad input."""

import itertools
import math

import numpy as np
import pytest
import torch

from tests.seeding import fresh_seed
from tests.slow import quick_first
from surge.geometry.alignment import (
    align_depth_affine,
    align_points_scale,
    align_points_scale_xyz_shift,
    align_points_scale_z_shift,
    alignment_objective,
    solve_scale,
)

D = torch.float64


def objective_1d(a, x, y, w, trunc):
    r = w * (a * x - y).abs()
    return (r.clamp_max(trunc) if trunc is not None else r).sum()


def points_problem(seed, n=9, outliers=0.0):
    g = torch.Generator().manual_seed(fresh_seed(seed))
    src = torch.randn(n, 3, generator=g, dtype=D)
    src[:, 2] = src[:, 2].abs() + 1.0
    scale = 0.5 + 2 * torch.rand((), generator=g, dtype=D)
    shift = torch.randn(3, generator=g, dtype=D)
    tgt = scale * src + shift + 0.05 * torch.randn(n, 3, generator=g, dtype=D)
    bad = torch.rand(n, generator=g) < outliers
    tgt[bad] += 5 * torch.randn(int(bad.sum()), 3, generator=g, dtype=D)
    weight = 0.2 + torch.rand(n, generator=g, dtype=D)
    return src, tgt, weight


@pytest.mark.parametrize("trunc", [None, 1.0, 0.05])
@pytest.mark.parametrize("seed", range(4))
def test_solve_scale_is_exact_optimum(seed, trunc):
    g = torch.Generator().manual_seed(fresh_seed(seed))
    x, y = torch.randn(2, 3, 17, generator=g, dtype=D)
    w = torch.rand(3, 17, generator=g, dtype=D)
    w[0, :5] = 0  # zero weights take no part
    a, obj, idx = solve_scale(x, y, w, trunc)
    for r in range(3):
        # The piecewise-linear optimum lies at some root y_i / x_i: try them all.
        brute = min(objective_1d(y[r, i] / x[r, i], x[r], y[r], w[r], trunc) for i in range(17))
        assert objective_1d(a[r], x[r], y[r], w[r], trunc) == pytest.approx(float(brute), rel=1e-9, abs=1e-12)
        assert float(obj[r]) == pytest.approx(float(brute), rel=1e-9, abs=1e-12)
        assert a[r] == pytest.approx(float(y[r, idx[r]] / x[r, idx[r]]))
        grid = torch.linspace(float(a[r]) - 3, float(a[r]) + 3, 4001, dtype=D)
        assert min(objective_1d(s, x[r], y[r], w[r], trunc) for s in grid) >= brute - 1e-9


def test_solve_scale_without_weight_gives_zero():
    a, obj, idx = solve_scale(torch.randn(2, 5), torch.randn(2, 5), torch.zeros(2, 5), 1.0)
    assert torch.equal(a, torch.zeros(2)) and torch.equal(idx, torch.full((2,), -1))


def scale_grid(solver_scale, points):
    """Scales 0.01..4 (the problems' true scales are 0.5..2.5), widened to contain the solver's answer:
    heavy outliers can put the optimum of the unconstrained objective elsewhere, even below zero."""
    lo, hi = min(0.01, float(solver_scale) - 0.5), max(4.0, float(solver_scale) + 0.5)
    return torch.linspace(lo, hi, points, dtype=D)


def best_z_shift(s, src, tgt, w, trunc):
    """For a fixed scale, the exact best z shift: one of the z residuals is zero."""
    t_candidates = tgt[:, 2] - s * src[:, 2]
    shifts = torch.zeros(len(t_candidates), 3, dtype=D)
    shifts[:, 2] = t_candidates
    values = [alignment_objective(src, tgt, w, s, sh, trunc) for sh in shifts]
    return min(values)


@pytest.mark.parametrize("trunc", [None, 1.0, 0.1])
@pytest.mark.parametrize("seed", quick_first(range(3), 1))
def test_scale_z_shift_matches_dense_scale_grid(seed, trunc):
    src, tgt, w = points_problem(seed, outliers=0.3)
    scale, shift = align_points_scale_z_shift(src, tgt, w, trunc)
    assert shift[:2].abs().max() == 0
    ours = float(alignment_objective(src, tgt, w, scale, shift, trunc))
    grid = scale_grid(scale, 1200)
    values = torch.stack([best_z_shift(s, src, tgt, w, trunc) for s in grid])
    # Never beaten by the grid, and the grid gets within its step times the objective's slope.
    assert float(values.min()) >= ours - 1e-9
    lipschitz = float((w[:, None] * src.abs()).sum())
    assert float(values.min()) <= ours + lipschitz * float(grid[1] - grid[0]) + 1e-9


@pytest.mark.parametrize("trunc", [None, 1.0])
@pytest.mark.parametrize("seed", range(3))
def test_scale_xyz_shift_is_best_anchored_solution(seed, trunc):
    # The ROE solver places one point exactly on its label: brute force over anchors x scale grid.
    src, tgt, w = points_problem(seed, n=7, outliers=0.3)
    scale, shift = align_points_scale_xyz_shift(src, tgt, w, trunc)
    ours = float(alignment_objective(src, tgt, w, scale, shift, trunc))
    brute = math.inf
    grid = scale_grid(scale, 800)
    for k, s in itertools.product(range(len(src)), grid):
        brute = min(brute, float(alignment_objective(src, tgt, w, s, tgt[k] - s * src[k], trunc)))
    assert brute >= ours - 1e-9
    assert brute <= ours + float((w[:, None] * src.abs()).sum()) * float(grid[1] - grid[0]) + 1e-9


def test_closed_forms_and_robustness():
    src, _, w = points_problem(0, n=40)
    tgt = 1.7 * src + torch.tensor([0.3, -0.2, 0.9], dtype=D)
    scale, shift = align_points_scale_xyz_shift(src, tgt, w)
    assert float(scale) == pytest.approx(1.7) and torch.allclose(shift, torch.tensor([0.3, -0.2, 0.9], dtype=D))
    tgt_z = 1.7 * src + torch.tensor([0, 0, 0.9], dtype=D)
    tgt_z[:10] += 50.0  # a quarter of outliers: the truncated L1 ignores them
    scale, shift = align_points_scale_z_shift(src, tgt_z, w, trunc=1.0)
    assert float(scale) == pytest.approx(1.7) and float(shift[2]) == pytest.approx(0.9)
    assert float(align_points_scale(src, -0.5 * src, w)) == pytest.approx(-0.5)
    depth = 1 + torch.rand(3, 30, dtype=D)
    s, t = align_depth_affine(depth, 2 * depth - 0.4, torch.ones_like(depth))
    assert torch.allclose(s, torch.full((3,), 2.0, dtype=D)) and torch.allclose(t, torch.full((3,), -0.4, dtype=D))


def test_batched_shapes_and_empty_samples():
    g = torch.Generator().manual_seed(fresh_seed(3))
    src = torch.randn(2, 3, 25, 3, generator=g) + torch.tensor([0, 0, 4.0])
    tgt = 2 * src + 1
    w = torch.ones(2, 3, 25)
    w[1, 2] = 0  # this sample has no valid point
    scale, shift = align_points_scale_xyz_shift(src, tgt, w, trunc=1.0)
    assert scale.shape == (2, 3) and shift.shape == (2, 3, 3)
    assert scale[1, 2] == 0 and torch.all(shift[1, 2] == 0)
    torch.testing.assert_close(scale[w.sum(-1) > 0], torch.full((5,), 2.0), rtol=1e-5, atol=1e-5)
    for b, i in itertools.product(range(2), range(3)):  # same answer alone as in the batch
        if w[b, i].sum() > 0:
            alone = align_points_scale_xyz_shift(src[b, i], tgt[b, i], w[b, i], trunc=1.0)[0]
            assert float(alone) == pytest.approx(float(scale[b, i]), rel=1e-6)


@pytest.mark.parametrize("solver", [align_points_scale_z_shift, align_points_scale_xyz_shift])
def test_gradients_flow_like_a_closed_form(solver):
    src, tgt, w = points_problem(5, n=12, outliers=0.2)
    src.requires_grad_(True)
    tgt.requires_grad_(True)
    scale, shift = solver(src, tgt, w, 1.0)
    (scale * 3 + shift.sum()).backward()
    assert torch.isfinite(src.grad).all() and torch.isfinite(tgt.grad).all()
    assert src.grad.abs().sum() > 0 and tgt.grad.abs().sum() > 0
    # The chosen anchor/element is locally constant, so the map is smooth there: finite differences.
    torch.autograd.gradcheck(lambda a, b: solver(a, b, w, 1.0)[0], (src.detach().requires_grad_(), tgt.detach().requires_grad_()))


def test_bad_input_is_named():
    src = torch.randn(10, 3)
    with pytest.raises(ValueError, match="weight"):
        align_points_scale_z_shift(src, src, torch.ones(9))
    with pytest.raises(ValueError, match="src"):
        align_points_scale_xyz_shift(torch.randn(10, 2), torch.randn(10, 2), torch.ones(10))
    with pytest.raises(TypeError, match="weight"):
        align_points_scale(src, src, torch.ones(10, dtype=torch.long))



def test_moge_objective_takes_the_end_of_a_flat_stretch_that_its_slope_sums_give():
    # Depths 7, 2, 10, 7, 6, 4 -> 13.9, 1.4, 17, 13.9, 8.2, 9.8, weights 0.3. Anchored at 10 -> 17, the
    # roots (sorted) are 0 (the anchor), 31/30 twice, 1.2, 1.95, 2.2 with w|x| = 0.3 * (0, 3, 3, 6, 8, 4):
    # the slope is exactly 0 between 1.2 and 1.95, where every scale costs 3.3. MoGe's align takes the
    # first sorted root where 2 cumsum(w|x|) - sum(w|x|), summed in that order, is >= 0; in floating
    # point that sum is just below 0 at 1.2, so it takes 1.95 (MoGe's code returns scale 1.95, shift -2.5).
    src = torch.tensor([7.0, 2, 10, 7, 6, 4], dtype=D)
    tgt = torch.tensor([13.9, 1.4, 17, 13.9, 8.2, 9.8], dtype=D)
    weight = torch.full((6,), 0.3, dtype=D)
    wx = (torch.tensor([0.0, 3, 3, 6, 8, 4], dtype=D) * 0.3)
    slope = 2 * wx.cumsum(0) - wx.sum()
    assert slope[3] < 0 <= slope[4]
    scale, shift = align_depth_affine(src, tgt, weight, objective="moge")
    assert (float(scale), float(shift)) == pytest.approx((1.95, 17 - 1.95 * 10), rel=1e-12)
    for end in (1.2, 1.95):  # both ends are optimal: the exact objective may take either
        cost = float(alignment_objective(src[:, None], tgt[:, None], weight, torch.tensor(end, dtype=D),
                                         torch.tensor([17 - end * 10], dtype=D)))
        assert cost == pytest.approx(3.3, rel=1e-12)
    exact = align_depth_affine(src, tgt, weight)
    assert float(alignment_objective(src[:, None], tgt[:, None], weight, exact[0], exact[1][None])) == pytest.approx(3.3, rel=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_moge_objective_against_brute_force(seed):
    # Quantised predictions tie coordinates with the anchors, where MoGe's comparison of anchors differs.
    from tests.surge.metric_reference import roe_align

    src, tgt, w = points_problem(seed, n=12, outliers=0.2)
    src = (src / 0.5).round() * 0.5
    for objective, protocol in (("moge", "moge"), ("exact", "surge")):
        scale, shift = align_points_scale_xyz_shift(src, tgt, w, objective=objective)
        expected_scale, expected_shift = roe_align(src.numpy(), tgt.numpy(), w.numpy(), protocol)
        assert float(scale) == pytest.approx(expected_scale, rel=1e-9)
        np.testing.assert_allclose(shift.numpy(), expected_shift, rtol=1e-9, atol=1e-12)
        scale, shift = align_depth_affine(src[:, 2], tgt[:, 2], w, objective=objective)
        expected_scale, expected_shift = roe_align(src[:, 2:].numpy(), tgt[:, 2:].numpy(), w.numpy(), protocol)
        assert (float(scale), float(shift)) == pytest.approx((expected_scale, float(expected_shift[0])), rel=1e-9, abs=1e-12)
    with pytest.raises(ValueError, match="objective must be one of 'exact', 'moge', got 'l2'"):
        align_points_scale_xyz_shift(src, tgt, w, objective="l2")


@pytest.mark.parametrize("objective", ["exact", "moge"])
def test_degenerate_samples_are_the_same_under_both_objectives(objective):
    g = torch.Generator().manual_seed(fresh_seed(9))
    src, tgt = torch.randn(2, 4, 6, 3, generator=g, dtype=D)
    w = 0.5 + torch.rand(4, 6, generator=g, dtype=D)
    w[0] = 0  # no valid point
    w[1, [0, 1, 3, 4, 5]] = 0  # one valid point
    src[2] = src[2, 0]  # every point the same: a constant prediction
    scale, shift = align_points_scale_xyz_shift(src, tgt, w, objective=objective)
    assert scale[0] == 0 and torch.equal(shift[0], torch.zeros(3, dtype=D))
    assert scale[1] == 0 and torch.equal(shift[1], tgt[1, 2])  # the one point lands on its label
    # No scale is determined: the shift puts the best anchor (exact objective) on its label.
    best = min(range(6), key=lambda k: float((w[2, :, None] * (tgt[2] - tgt[2, k]).abs()).sum()))
    assert scale[2] == 0 and torch.equal(shift[2], tgt[2, best])
    alone = align_points_scale_xyz_shift(src[3], tgt[3], w[3], objective=objective)
    assert float(scale[3]) == pytest.approx(float(alone[0]), rel=1e-12) and scale[3] != 0
    # With a z shift only, x and y still set the scale of one point; its z lands on the label.
    z_scale, z_shift = align_points_scale_z_shift(src[1], tgt[1], w[1], objective=objective)
    assert float(z_scale * src[1, 2, 2] + z_shift[2]) == pytest.approx(float(tgt[1, 2, 2]), rel=1e-12)
    d_scale, d_shift = align_depth_affine(src[1, :, 2], tgt[1, :, 2], w[1], objective=objective)
    assert d_scale == 0 and d_shift == tgt[1, 2, 2]
