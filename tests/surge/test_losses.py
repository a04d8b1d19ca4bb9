"""Training losses: known answers, invariances, per-sample independence, label-type weighting."""

import math

import pytest
import torch

import surge_ops
from tests.seeding import fresh_seed
from tests.surge.metric_reference import CELLS
from surge.data.synthetic import render_scene
from surge.geometry.alignment import align_points_scale_z_shift
from surge.losses import (
    DEFAULT_LOSS_PROTOCOL,
    DEFAULT_TERMS,
    LossSet,
    LossTerm,
    focal_from_intrinsics,
    global_point_loss,
    gradient_matching_loss,
    local_point_loss,
    normal_loss,
    point_gradient_loss,
)

D = torch.float64


def batch(seeds=(1, 2), size=(40, 52)):
    scenes = [render_scene(s, *size) for s in seeds]
    gt = torch.stack([torch.from_numpy(s["points"]) for s in scenes]).double()
    mask = torch.stack([torch.from_numpy(s["mask"]) for s in scenes])
    K = torch.stack([torch.from_numpy(s["intrinsics"]) for s in scenes]).double()
    return gt, mask, K


def noisy(gt, mask, seed=0, amount=0.03):
    g = torch.Generator().manual_seed(seed)
    clean = torch.where(mask[..., None], gt, 1.0)
    return clean * (1 + amount * torch.randn(clean.shape, generator=g, dtype=D))


def gens(n, seed=0):
    return [torch.Generator().manual_seed(seed + i) for i in range(n)]


@pytest.mark.parametrize("protocol", ["moge", "surge"])
def test_global_loss_matches_its_definition(protocol):
    gt, mask, _ = batch()
    pred = noisy(gt, mask)
    loss, scale = global_point_loss(pred, gt, mask, align_resolution=16, protocol=protocol)
    for b in range(2):  # float64 reference from the definition (alignment tested separately)
        # 40 x 52 onto 16 x 16: ratios 2.5 and 3.25, where the grid rules pick different pixels.
        cells = [c for c in CELLS[protocol](mask[b].numpy(), 16, 16) if c is not None]
        rows, cols = torch.tensor([c[0] for c in cells]), torch.tensor([c[1] for c in cells])
        p_lr, g_lr = pred[b, rows, cols], gt[b, rows, cols]
        w = 1 / g_lr[..., 2].clamp_min(1e-2)
        s, t = align_points_scale_z_shift(p_lr, g_lr, w, 1.0)
        weight = mask[b] / gt[b, ..., 2].nan_to_num(1.0)
        weight = weight.clamp_max(10 * weight[mask[b]].mean())
        ref = ((s * pred[b] + t - gt[b].nan_to_num(1.0)).abs() * weight[..., None]).mean()
        assert float(loss[b]) == pytest.approx(float(ref), rel=1e-10)
        assert float(scale[b]) == pytest.approx(float(s))


@pytest.mark.slow
def test_global_and_local_losses_are_affine_invariant():
    gt, mask, K = batch()
    pred = noisy(gt, mask)
    focal = focal_from_intrinsics(K)
    moved = 2.5 * pred + torch.tensor([0.0, 0.0, 0.7], dtype=D)
    a, scale_a = global_point_loss(pred, gt, mask, align_resolution=12)
    b, scale_b = global_point_loss(moved, gt, mask, align_resolution=12)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(scale_a, 2.5 * scale_b)
    perfect, _ = global_point_loss(torch.where(mask[..., None], gt, 1.0) / 3 - torch.tensor([0, 0, 0.2], dtype=D), gt, mask)
    assert perfect.abs().max() < 1e-12
    kwargs = dict(level=4, align_resolution=8, num_patches=8)
    loc = local_point_loss(pred, gt, mask, focal, scale_a, generators=gens(2), **kwargs)
    moved3 = 0.5 * pred + torch.tensor([0.3, -0.1, 0.7], dtype=D)
    loc_moved = local_point_loss(moved3, gt, mask, focal, 2 * scale_a, generators=gens(2), **kwargs)
    torch.testing.assert_close(loc, loc_moved)
    assert (loc > 0).all()
    clean = torch.where(mask[..., None], gt, 1.0)
    assert local_point_loss(clean, gt, mask, focal, torch.ones(2, dtype=D), generators=gens(2), **kwargs).abs().max() < 1e-12


@pytest.mark.slow
def test_per_sample_values_do_not_depend_on_the_batch():
    gt, mask, K = batch(seeds=(3, 4, 5))
    pred = noisy(gt, mask, seed=1)
    losses = LossSet(terms={**DEFAULT_TERMS, "loc16": LossTerm("loc", level=16, align_resolution=4, num_patches=32),
                            "glob": LossTerm("glob", align_resolution=12), "loc4": LossTerm("loc", 4, 8, 8)})
    labels = ["synthetic", "sfm", "lidar"]
    together, _ = losses(pred, gt, mask, K, labels, gens(3))
    for b in range(3):
        alone, _ = losses(pred[b : b + 1], gt[b : b + 1], mask[b : b + 1], K[b : b + 1], labels[b : b + 1], [gens(3)[b]])
        assert float(alone[0]) == pytest.approx(float(together[b]), rel=1e-12)


def test_label_types_pick_the_paper_terms():
    gt, mask, K = batch(seeds=(6, 7, 8))
    pred = noisy(gt, mask, seed=2)
    terms = {"glob": LossTerm("glob", align_resolution=12), "loc4": LossTerm("loc", 4, 8, 8),
             "loc16": LossTerm("loc", 16, 4, 16), "loc64": LossTerm("loc", 64, 4, 16), "pgm": LossTerm("pgm")}
    total, values = LossSet(terms=terms)(pred, gt, mask, K, ["synthetic", "sfm", "lidar"], gens(3))
    expected_synthetic = sum(float(values[n][0]) for n in ("glob", "loc4", "loc16", "loc64")) + 10 * float(values["pgm"][0])
    assert float(total[0]) == pytest.approx(expected_synthetic)
    assert float(total[1]) == pytest.approx(sum(float(values[n][1]) for n in ("glob", "loc4", "loc16")))
    assert float(total[2]) == pytest.approx(float(values["glob"][2] + values["loc4"][2]))
    # pgm goes through surge_ops with the label's occlusion edges.
    clean_gt = torch.where(mask[..., None], gt, 1.0)
    edges = surge_ops.occlusion_edges(clean_gt, mask)
    torch.testing.assert_close(values["pgm"], surge_ops.pgm_loss(pred, clean_gt, mask, edges, reduction="none"))


def test_pgm_term_is_scale_invariant_and_zero_when_exact():
    gt, mask, _ = batch()
    pred = noisy(gt, mask)
    torch.testing.assert_close(point_gradient_loss(pred, gt, mask), point_gradient_loss(4 * pred, gt, mask))
    assert point_gradient_loss(torch.where(mask[..., None], gt, 1.0) * 2, gt, mask).abs().max() < 1e-12


def tilted_plane(h, w, degrees):
    u = (torch.arange(w, dtype=D) + 0.5) / w - 0.5
    v = (torch.arange(h, dtype=D) + 0.5) / h - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    rays = torch.stack([uu, vv, torch.ones_like(uu)], -1)
    n = torch.tensor([0.0, math.sin(math.radians(degrees)), -math.cos(math.radians(degrees))], dtype=D)
    return (rays * ((torch.tensor([0, 0, 3.0], dtype=D) @ n) / (rays @ n))[..., None])[None]


@pytest.mark.parametrize("degrees", [0.5, 2.0, 10.0])
def test_normal_loss_known_angle(degrees):
    gt, pred = tilted_plane(9, 12, 0.0), tilted_plane(9, 12, degrees)
    mask = torch.ones(1, 9, 12, dtype=torch.bool)
    angle, beta = max(math.radians(degrees), math.radians(1)), math.radians(3)
    smooth = 0.5 * angle**2 / beta if angle < beta else angle - 0.5 * beta
    assert float(normal_loss(pred, gt, mask)) == pytest.approx(4 * smooth / (4 * 12), rel=1e-6)


def test_gradient_matching_known_ramp():
    gt, mask, _ = batch(seeds=(9,))
    clean = torch.where(mask[..., None], gt, 1.0)
    ramp = torch.exp(0.05 * torch.arange(clean.shape[2], dtype=D))  # log-depth grows 0.05 per column
    pred = clean * ramp[None, None, :, None]
    assert float(gradient_matching_loss(pred, gt, mask)) == pytest.approx(0.5 * 0.05, rel=1e-9)
    assert float(gradient_matching_loss(7 * clean, gt, mask)) == pytest.approx(0, abs=1e-12)


def test_gradients_are_finite_and_nan_labels_are_ignored():
    gt, mask, K = batch()
    gt = gt.clone()
    gt[0, 3:6, 4:9] = torch.nan  # NaN inside the claimed-valid region counts as invalid
    mask = mask.clone()
    mask[0, 3:6, 4:9] = True
    pred = noisy(torch.nan_to_num(gt, 1.0), mask).float().requires_grad_()
    terms = {"glob": LossTerm("glob", align_resolution=12), "loc4": LossTerm("loc", 4, 8, 8), "pgm": LossTerm("pgm"),
             "normal": LossTerm("normal"), "gm": LossTerm("gm")}
    weights = {"synthetic": {"glob": 1, "loc4": 1, "pgm": 10, "normal": 1, "gm": 1}}
    total, _ = LossSet(label_weights=weights, terms=terms)(pred, gt.float(), mask, K.float(), ["synthetic"] * 2, gens(2))
    total.sum().backward()
    assert torch.isfinite(total).all() and torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


def test_loss_grids_follow_the_protocol_and_moge_is_the_default():
    gt, mask, K = batch(seeds=(3, 4))
    pred = noisy(gt, mask, seed=5)
    focal = focal_from_intrinsics(K)
    glob = {p: global_point_loss(pred, gt, mask, align_resolution=16, protocol=p) for p in ("moge", "surge")}
    assert DEFAULT_LOSS_PROTOCOL == "moge"
    torch.testing.assert_close(global_point_loss(pred, gt, mask, align_resolution=16), glob["moge"], rtol=0, atol=0)
    assert not torch.allclose(glob["moge"][0], glob["surge"][0], rtol=1e-6, atol=0)
    # 40 x 52 patches of level 4 are 19 x 19 pixels, onto 8 x 8 grids (ratio 2.375).
    kwargs = dict(level=4, align_resolution=8, num_patches=8)
    loc = {p: local_point_loss(pred, gt, mask, focal, glob[p][1], generators=gens(2), protocol=p, **kwargs) for p in ("moge", "surge")}
    assert not torch.allclose(loc["moge"], loc["surge"], rtol=1e-6, atol=0)
    # LossSet hands its protocol to both terms.
    terms = {"glob": LossTerm("glob", align_resolution=16), "loc4": LossTerm("loc", 4, 8, 8)}
    _, values = LossSet(label_weights={"lidar": {"glob": 1.0, "loc4": 1.0}}, terms=terms, protocol="surge")(
        pred, gt, mask, K, ["lidar"] * 2, gens(2))
    torch.testing.assert_close(values["glob"], glob["surge"][0], rtol=0, atol=0)
    torch.testing.assert_close(values["loc4"], loc["surge"], rtol=0, atol=0)
    assert LossSet().protocol == "moge"
    with pytest.raises(ValueError, match="protocol must be one of 'moge', 'surge', got 'exact'"):
        LossSet(protocol="exact")
    with pytest.raises(ValueError, match="protocol"):
        global_point_loss(pred, gt, mask, protocol="MoGe")


def plane_whose_balls_hold(side: int, level: int, spread: float, seed: int):
    """(gt [1, side, side, 3], focal [1]) of a fronto-parallel plane at a random depth and pixel pitch,
    where L_loc's 3-D ball of ``level`` has a radius of ``0.5 / level * diagonal / spread`` pixels: the
    focal handed to the loss is ``spread`` times the plane's own."""
    g = torch.Generator().manual_seed(seed)
    depth, pitch = 1 + 4 * torch.rand((), generator=g, dtype=D), 0.01 + 0.04 * torch.rand((), generator=g, dtype=D)
    offsets = torch.arange(side, dtype=D) + 0.5 - side / 2
    rows, cols = torch.meshgrid(offsets, offsets, indexing="ij")
    gt = torch.stack([cols * pitch, rows * pitch, torch.full_like(rows, float(depth))], -1)[None]
    focal = depth / (pitch * math.hypot(side, side)) * spread
    return gt, focal.reshape(1)


def jittered(gt, seed):
    """``gt`` moved by a fifth of its pixel pitch at random: noise on the scale of a patch, not of the depth."""
    pitch = gt[0, 0, 1, 0] - gt[0, 0, 0, 0]
    return gt + 0.2 * pitch * torch.randn(gt.shape, generator=torch.Generator().manual_seed(seed), dtype=D)


def test_loc16_on_a_64_map_needs_32_points_under_moge_and_half_the_window_under_surge():
    """Level 16 on 64 x 64: 7 x 7 windows. A ball of radius 2.83 / spread pixels holds the 25 pixels
    within sqrt(8) of its anchor for spread in (0.943, 1): MoGe's affine_invariant_local_loss needs 32
    valid points and keeps none of these patches, "surge" keeps them (ceil(49 / 2) = 25)."""
    spread = 0.95 + 0.045 * float(torch.rand(()))
    gt, focal = plane_whose_balls_hold(64, 16, spread, fresh_seed(1))
    mask = torch.ones(1, 64, 64, dtype=torch.bool)
    kwargs = dict(level=16, align_resolution=8, num_patches=64)
    loss = {}
    for protocol in ("moge", "surge"):
        pred = jittered(gt, fresh_seed(2)).requires_grad_()
        loss[protocol] = local_point_loss(pred, gt, mask, focal, torch.ones(1, dtype=D), generators=gens(1, fresh_seed(3)),
                                          protocol=protocol, **kwargs)
        loss[protocol].sum().backward()
        if protocol == "moge":
            assert torch.equal(loss["moge"], torch.zeros(1, dtype=D)) and torch.equal(pred.grad, torch.zeros_like(pred))
        else:
            assert loss["surge"] > 0 and pred.grad.abs().sum() > 0
    # Balls that hold the whole 7 x 7 window (radius > 3 sqrt(2)): MoGe's rule keeps them too.
    gt, focal = plane_whose_balls_hold(64, 16, 0.6, fresh_seed(4))
    pred = jittered(gt, fresh_seed(5))
    assert local_point_loss(pred, gt, mask, focal, torch.ones(1, dtype=D), generators=gens(1), protocol="moge", **kwargs) > 0


def test_protocols_agree_where_the_grids_pick_the_same_pixels_and_windows_hold_32_points():
    """At an integer window-to-grid ratio both grid rules pick the same pixels, and a 25 x 25 window
    (level 4 on 64 x 64) needs 32 points under both: the two protocols give the same loss."""
    seed = fresh_seed(6)
    gt, mask, K = batch(seeds=(seed % 1000, seed % 1000 + 1), size=(64, 64))
    pred = noisy(gt, mask, seed=seed)
    focal = focal_from_intrinsics(K)
    radius = math.ceil(0.5 / 4 * math.hypot(64, 64))
    kwargs = dict(level=4, align_resolution=2 * radius + 1, num_patches=8)
    moge, surge = (local_point_loss(pred, gt, mask, focal, torch.ones(2, dtype=D), generators=gens(2, seed), protocol=p, **kwargs)
                   for p in ("moge", "surge"))
    assert (moge > 0).all()
    torch.testing.assert_close(moge, surge, rtol=0, atol=0)


@pytest.mark.parametrize("protocol", ["moge", "surge"])
def test_degenerate_samples_cost_nothing(protocol):
    # A batch where nothing is valid, and one whose samples have no valid pixel or a single one (MoGe's
    # solvers raise IndexError on the first and return garbage scales for the others).
    gt, mask, K = batch(seeds=(1, 2, 3))
    focal = focal_from_intrinsics(K)
    pred = noisy(gt, mask).requires_grad_()
    kwargs = dict(level=4, align_resolution=8, num_patches=8, protocol=protocol)
    nothing = torch.zeros_like(mask)
    loss, scale = global_point_loss(pred, gt, nothing, align_resolution=16, protocol=protocol)
    loc = local_point_loss(pred, gt, nothing, focal, scale, generators=gens(3), **kwargs)
    (loss.sum() + loc.sum()).backward()
    assert torch.equal(loss, torch.zeros(3, dtype=D)) and torch.equal(scale, torch.zeros(3, dtype=D))
    assert torch.equal(loc, torch.zeros(3, dtype=D)) and torch.equal(pred.grad, torch.zeros_like(pred))
    partial = mask.clone()
    partial[0] = False
    partial[1] = False
    partial[1, 10, 20] = True
    loss, scale = global_point_loss(pred.detach(), gt, partial, align_resolution=16, protocol=protocol)
    assert loss[0] == 0 and loss[1] == 0 and scale[0] == 0 and scale[1] == 0
    alone, _ = global_point_loss(pred.detach()[2:], gt[2:], partial[2:], align_resolution=16, protocol=protocol)
    assert float(loss[2]) == pytest.approx(float(alone[0]), rel=1e-12) and loss[2] > 0


def test_configuration_errors_are_named():
    with pytest.raises(ValueError, match="unknown loss term 'loc8'"):
        LossSet(label_weights={"synthetic": {"loc8": 1.0}})
    with pytest.raises(ValueError, match="kind must be one of 'glob', 'loc', 'pgm', 'normal', 'gm', got 'laplace'"):
        LossTerm("laplace")
    with pytest.raises(ValueError, match="num_patches must be an int >= 1, got 0"):
        LossTerm("loc", num_patches=0)
    with pytest.raises(TypeError, match="level must be an int, got '4'"):
        LossTerm("loc", level="4")
    gt, mask, K = batch(seeds=(1,))
    with pytest.raises(ValueError, match="unknown label type 'stereo'"):
        LossSet()(gt, gt, mask, K, ["stereo"])
    with pytest.raises(ValueError, match="mask"):
        global_point_loss(gt, gt, mask[:, :-1])
