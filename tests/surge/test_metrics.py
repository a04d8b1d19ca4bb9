"""Metrics on hand-built point maps with known answers (float64 references)."""

import math

import numpy as np
import pytest
import torch

from tests.seeding import fresh_seed
from tests.surge import metric_reference as reference
from surge.data.synthetic import render_scene
from surge.geometry.alignment import align_depth_affine, align_points_scale_xyz_shift, alignment_objective
from surge.metrics import (
    DEFAULT_PROTOCOL,
    METRIC_NAMES,
    MetricAccumulator,
    abs_rel_glob,
    abs_rel_loc,
    depth_metrics,
    evaluate_sample,
    get_protocol,
    mae_normal,
)
from surge.metrics import PROTOCOLS as PROTOCOLS_BY_NAME

D = torch.float64
GRID = 20  # alignment grid side for the scene tests (MoGe's 64 is the default; the answers do not change)


def plane_points(h=24, w=32, depth=3.0, tilt_degrees=0.0):
    """A plane through (0, 0, depth) seen by a camera with focal 1: the ray hits of each pixel."""
    u = (torch.arange(w, dtype=D) + 0.5) / w - 0.5
    v = (torch.arange(h, dtype=D) + 0.5) / h - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    rays = torch.stack([uu, vv, torch.ones_like(uu)], -1)
    a = math.radians(tilt_degrees)
    normal = torch.tensor([0.0, math.sin(a), -math.cos(a)], dtype=D)
    t = (torch.tensor([0, 0, depth], dtype=D) @ normal) / (rays @ normal)
    return rays * t[..., None]


@pytest.fixture(scope="module")
def scene():
    s = render_scene(4, 36, 44)
    return (torch.from_numpy(s["points"]).double(), torch.from_numpy(s["mask"]), torch.from_numpy(s["instances"]))


def test_perfect_prediction_scores_zero(scene):
    gt, mask, instances = scene
    pred = torch.where(mask[..., None], gt, 0.0)
    m = evaluate_sample(pred, gt, mask, instances, align_resolution=GRID)
    for name in ("abs_rel_glob", "abs_rel_loc", "mae_normal", "depth_abs_rel"):
        assert m[name] == pytest.approx(0, abs=1e-6), name
    assert m["depth_delta1"] == 1 and m["points_delta1"] == 1


def test_scale_and_shift_vanish_after_alignment(scene):
    gt, mask, instances = scene
    pred = torch.where(mask[..., None], (gt - torch.tensor([0.3, -0.2, 1.0], dtype=D)) / 2.5, 0.0)
    m = evaluate_sample(pred, gt, mask, instances, align_resolution=GRID)
    for name in ("abs_rel_glob", "abs_rel_loc", "mae_normal", "depth_abs_rel"):
        assert m[name] == pytest.approx(0, abs=1e-6), name


def test_local_alignment_is_per_instance(scene):
    gt, mask, instances = scene
    pred = gt.clone()
    for i in torch.unique(instances[mask]).tolist():  # every instance gets its own scale and shift
        region = instances == i
        pred[region] = gt[region] * (1 + 0.3 * i) + torch.tensor([0.1 * i, 0.0, -0.05 * i], dtype=D)
    pred = torch.where(mask[..., None], pred, 0.0)
    assert abs_rel_loc(pred, gt, mask, instances, GRID) == pytest.approx(0, abs=1e-6)
    assert abs_rel_glob(pred, gt, mask, GRID) > 0.01


@pytest.mark.parametrize("protocol, eps", [("moge", 1e-6), ("surge", 0.0)])
def test_single_outlier_gives_its_share(protocol, eps):
    gt = plane_points(12, 16, tilt_degrees=25)
    mask = torch.ones(gt.shape[:2], dtype=torch.bool)
    pred = gt.clone()
    pred[5, 7] += torch.tensor([0.0, 0.0, 0.4], dtype=D)  # the L1 alignment ignores one outlier
    expected = 0.4 / (float(gt[5, 7].norm()) + eps) / mask.numel()
    assert abs_rel_glob(pred, gt, mask, 16, protocol) == pytest.approx(expected, rel=1e-9)
    # Depth: the same pixel's relative depth error over all pixels.
    expected_depth = 0.4 / (float(gt[5, 7, 2]) + eps) / mask.numel()
    assert depth_metrics(pred[..., 2], gt[..., 2], mask, 16, protocol)["depth_abs_rel"] == pytest.approx(expected_depth, rel=1e-9)


@pytest.mark.parametrize("tilt", [5.0, 20.0, 41.0])
def test_plane_with_known_normal_error(tilt):
    gt = plane_points()
    pred = plane_points(tilt_degrees=tilt)
    mask = torch.ones(gt.shape[:2], dtype=torch.bool)
    assert mae_normal(pred, gt, mask) == pytest.approx(tilt, abs=1e-6)


def test_high_frequency_error_shows_in_normals_not_in_abs_rel():
    # The paper's Figure 2: two perturbations of equal amplitude along the viewing rays.
    gt = plane_points(30, 40, tilt_degrees=30)
    mask = torch.ones(gt.shape[:2], dtype=torch.bool)
    ii, jj = torch.meshgrid(torch.arange(30, dtype=D), torch.arange(40, dtype=D), indexing="ij")
    low = torch.sin(math.pi * jj / 39) * torch.sin(math.pi * ii / 29)  # one smooth bump
    high = 0.5 * torch.sin(2 * math.pi * (ii + 2 * jj) / 7)  # ripples a few pixels wide, half the bump's peak
    results = {}
    for name, pattern in (("low", low), ("high", high)):
        pred = gt * (1 + 0.01 * pattern[..., None])
        results[name] = (abs_rel_glob(pred, gt, mask, GRID), mae_normal(pred, gt, mask))
    (rel_low, normal_low), (rel_high, normal_high) = results["low"], results["high"]
    assert rel_high < 2 * rel_low  # pointwise error: about the same
    assert normal_high > 5 * normal_low and normal_high > 5  # normals: far worse


def test_nan_labels_count_as_invalid_and_bad_input_is_named(scene):
    gt, mask, instances = scene
    gt = gt.clone()
    gt[0, :5] = torch.nan
    m = evaluate_sample(torch.where(torch.isfinite(gt), gt, 0.0), gt, mask | True, instances, align_resolution=GRID)
    assert m["abs_rel_glob"] == pytest.approx(0, abs=1e-6)
    with pytest.raises(ValueError, match="gt"):
        abs_rel_glob(gt, gt[:, :-1], mask)
    with pytest.raises(ValueError, match="mask"):
        mae_normal(gt, gt, mask[:-1])
    bad = gt.clone()
    bad[mask] = torch.nan
    with pytest.raises(ValueError, match="pred has non-finite"):
        abs_rel_glob(bad, gt, mask)
    nothing = torch.zeros_like(mask)
    assert math.isnan(abs_rel_glob(gt, gt, nothing)) and math.isnan(abs_rel_loc(gt, gt, nothing, instances))


def test_accumulator_reports_per_dataset_and_mean():
    acc = MetricAccumulator()
    acc.add("a", {"abs_rel_glob": 0.1, "mae_normal": 10.0})
    acc.add("a", {"abs_rel_glob": 0.3, "mae_normal": math.nan})
    acc.add("b", {"abs_rel_glob": 0.5})
    report = acc.report()
    assert report["a"] == pytest.approx({"abs_rel_glob": 0.2, "mae_normal": 10.0})
    assert report["mean"] == pytest.approx({"abs_rel_glob": 0.35, "mae_normal": 10.0})
    text = MetricAccumulator.format(report)
    assert "35.00" in text and "10.00" in text


# ---------------------------------------------------------------------------------------------------
# Protocols: each difference between MoGe's evaluation ("moge") and ours ("surge") on a small input that
# shows it, against the loop-based re-statements in tests/surge/metric_reference.py.

PROTOCOLS = ("moge", "surge")


def assert_metrics_match_reference(pred, gt, mask, instances, resolution):
    """Both protocols against the reference; returns {protocol: evaluate_sample result}."""
    results = {}
    arrays = [t.numpy() for t in (pred, gt, mask)]
    for protocol in PROTOCOLS:
        m = evaluate_sample(pred, gt, mask, instances, resolution, protocol)
        assert m["abs_rel_glob"] == pytest.approx(reference.abs_rel_glob(*arrays, resolution, protocol), rel=1e-9)
        rel, delta1 = reference.depth_metrics(pred[..., 2].numpy(), gt[..., 2].numpy(), mask.numpy(), resolution, protocol)
        assert m["depth_abs_rel"] == pytest.approx(rel, rel=1e-9) and m["depth_delta1"] == pytest.approx(delta1, abs=1e-12)
        if instances is not None:
            loc = reference.abs_rel_loc(*arrays, instances.numpy(), resolution, protocol)
            assert (math.isnan(m["abs_rel_loc"]) and loc is None) or m["abs_rel_loc"] == pytest.approx(loc, rel=1e-9)
        results[protocol] = m
    return results


def noisy(gt, seed, scale=0.7, noise=0.03):
    g = torch.Generator().manual_seed(fresh_seed(seed))
    shift = torch.tensor([0.1, -0.2, 0.5], dtype=D)
    return scale * gt * (1 + noise * torch.randn(gt.shape, generator=g, dtype=D)) + shift


def small_scene(seed, height, width, holes):
    s = render_scene(seed, height, width)
    g = torch.Generator().manual_seed(fresh_seed(seed))
    mask = torch.from_numpy(s["mask"]) & (torch.rand(height, width, generator=g) > holes)
    gt = torch.where(mask[..., None], torch.from_numpy(s["points"]).double(), 1.0)
    return gt, mask, torch.from_numpy(s["instances"]).long()


def first_draw_where_protocols_differ(draw, attempts=40):
    """The first ``draw(attempt)`` -> (pred, gt, mask) whose AbsRel_glob differs by more than 1e-4
    between the protocols (far above what the 1e-6 of the denominators does at these scales)."""
    for attempt in range(attempts):
        pred, gt, mask = draw(attempt)
        values = [abs_rel_glob(pred, gt, mask, 8, protocol) for protocol in PROTOCOLS]
        if abs(values[0] / values[1] - 1) > 1e-4:
            return pred, gt, mask
    pytest.fail(f"no draw in {attempts} showed the difference")


def test_grid_windows_at_a_non_integer_ratio():
    # 15 x 20 onto 8 x 8 (ratios 1.875 and 2.5) with holes: MoGe's windows pick other pixels, and where
    # the two pixels defining the alignment change, so does the answer.
    def draw(attempt):
        gt, mask, _ = small_scene(40 + attempt, 15, 20, holes=0.4)
        return noisy(gt, attempt, noise=0.05), gt, mask

    assert_metrics_match_reference(*first_draw_where_protocols_differ(draw), None, 8)


def test_random_scenes_match_the_reference_in_both_protocols():
    for seed, (height, width) in enumerate([(18, 22), (6, 7)]):  # the second is smaller than the 8 x 8 grid
        gt, mask, instances = small_scene(20 + seed, height, width, holes=0.2)
        assert_metrics_match_reference(noisy(gt, seed), gt, mask, instances, 8)


def blocky_instances():
    """16 x 16 on an 8 x 8 grid (2 x 2 pixels a cell, both rules agree): instance 2 covers 10 cells,
    instance 4 nine, instance 1 only the lower-right pixel of 12 cells whose upper-left pixel, which
    wins the global grid's tie, belongs to the background instance 3."""
    instances = torch.full((16, 16), 3, dtype=torch.long)
    for n, (row, instance) in enumerate([(0, 2)] * 8 + [(2, 2)] * 2 + [(4, 4)] * 8 + [(6, 4)]):
        column = 2 * (n % 8)
        instances[row : row + 2, column : column + 2] = instance
    for n in range(12):
        row, column = 8 + 2 * (n // 6), 2 * (n % 6)
        instances[row + 1, column + 1] = 1
    return instances


def test_instances_on_the_global_grid_and_the_ten_cell_threshold():
    instances = blocky_instances()
    g = torch.Generator().manual_seed(fresh_seed(7))
    gt = plane_points(16, 16, tilt_degrees=30) + 0.05 * torch.rand(16, 16, 3, generator=g, dtype=D)
    mask = torch.ones(16, 16, dtype=torch.bool)
    pred = gt.clone()
    for instance in range(1, 5):  # each instance its own distortion, so each one's error differs
        region = instances == instance
        pred[region] = noisy(gt, instance, scale=0.5 + 0.2 * instance, noise=0.02 * instance)[region]
    m = assert_metrics_match_reference(pred, gt, mask, instances, 8)
    arrays = [t.numpy() for t in (pred, gt, mask, instances)]
    # Instance 1 counts only with its own grid; instance 4 (9 cells) never; instance 2 (10 cells) always.
    for protocol in PROTOCOLS:
        with_nine = reference.abs_rel_loc(*arrays, 8, protocol, min_cells=9)
        assert m[protocol]["abs_rel_loc"] != pytest.approx(with_nine, rel=1e-6)
    without_1 = np.where(arrays[3] == 1, 0, arrays[3])
    assert m["moge"]["abs_rel_loc"] == pytest.approx(reference.abs_rel_loc(*arrays[:3], without_1, 8, "moge"), rel=1e-12)
    # ... and under "surge" instance 1 counts: leaving it out changes the mean (a continuous random
    # error of its own cannot land on the others' mean to 1e-9)
    assert m["surge"]["abs_rel_loc"] != pytest.approx(reference.abs_rel_loc(*arrays[:3], without_1, 8, "surge"), rel=1e-9)


def test_relative_denominators_at_a_small_scale():
    # A scene a few millimetres across: MoGe's |gt| + 1e-6 is visible.
    gt, mask, _ = small_scene(12, 16, 16, holes=0.0)
    gt = gt * 1e-3
    m = assert_metrics_match_reference(noisy(gt, 2), gt, mask, None, 8)  # integer ratio: the same grid
    for name in ("abs_rel_glob", "depth_abs_rel"):
        assert 1e-4 < 1 - m["moge"][name] / m["surge"][name] < 0.1, name


def test_depth_delta1_behind_the_camera():
    # Depths from 0.05 to 4 (a ground plane); the three nearest rows predicted behind the camera.
    g = torch.Generator().manual_seed(fresh_seed(3))
    depth = torch.linspace(0.05, 4, 16, dtype=D)[:, None] * (1 + 0.1 * torch.rand(16, 16, generator=g, dtype=D))
    gt = torch.stack([torch.zeros_like(depth), torch.zeros_like(depth), depth], -1)
    pred = gt.clone()
    pred[:3, :, 2] *= -1
    mask = torch.ones(16, 16, dtype=torch.bool)
    m = assert_metrics_match_reference(pred, gt, mask, None, 8)
    # Where the aligned depth is negative both ratios are, so MoGe's "max(ratio) < 1.25" holds there.
    for protocol in PROTOCOLS:
        behind = reference.aligned_depth(pred[..., 2].numpy(), depth.numpy(), mask.numpy(), 8, protocol) < 0
        assert 0.05 < behind.mean() < 0.2
        assert m["moge"]["depth_delta1"] - m["surge"]["depth_delta1"] == pytest.approx(behind.mean(), abs=1e-12)


def test_tied_predictions_change_moge_anchor_choice():
    # Quantised (tied) predictions, as bf16 gives them, on an 8 x 8 map (the grid is the map under both
    # rules): MoGe's solver drops the cost of the points tied with an anchor, and sometimes returns a
    # worse alignment.
    def draw(attempt):
        gt, mask, _ = small_scene(30 + attempt, 8, 8, holes=0.2)
        return (noisy(gt, attempt, noise=0.1) / 0.25).round() * 0.25, gt, mask

    pred, gt, mask = first_draw_where_protocols_differ(draw)
    assert_metrics_match_reference(pred, gt, mask, None, 8)
    cells = torch.nonzero(mask.reshape(-1))[:, 0]
    src, tgt = pred.reshape(-1, 3)[cells], gt.reshape(-1, 3)[cells]
    weight = 1 / tgt.norm(dim=-1)
    objectives = {}
    for objective in ("moge", "exact"):
        scale, shift = align_points_scale_xyz_shift(src, tgt, weight, objective=objective)
        objectives[objective] = float(alignment_objective(src, tgt, weight, scale, shift))
    assert objectives["exact"] < objectives["moge"]  # ours reaches the lower objective


def test_solver_objectives_on_a_hand_made_tie():
    # Predicted depths 2, 0, 0, 2, 0 against 5, 0, 0.5, 5, 1. Anchored at any of the zeros, MoGe's value
    # leaves out the other zeros' costs and reads 0; it keeps the last such anchor (0 -> 1: scale 2,
    # true cost 1.5), where the exact optimum is anchored at 0 -> 0.5 (scale 2.25, cost 1).
    src = torch.tensor([2.0, 0, 0, 2, 0], dtype=D)
    tgt = torch.tensor([5.0, 0, 0.5, 5, 1], dtype=D)
    weight = torch.ones(5, dtype=D)
    for objective, protocol in (("moge", "moge"), ("exact", "surge")):
        scale, shift = align_depth_affine(src, tgt, weight, objective=objective)
        expected_scale, expected_shift = reference.roe_align(src[:, None].numpy(), tgt[:, None].numpy(), weight.numpy(), protocol)
        assert (float(scale), float(shift)) == pytest.approx((expected_scale, float(expected_shift[0])), rel=1e-12)
    assert (float(align_depth_affine(src, tgt, weight, objective="moge")[0]), float(align_depth_affine(src, tgt, weight)[0])) == (2.0, 2.25)


def test_degenerate_samples_are_defined_in_both_protocols():
    gt = plane_points(12, 12, tilt_degrees=10)
    nothing = torch.zeros(12, 12, dtype=torch.bool)
    one = nothing.clone()
    one[4, 7] = True
    instances = torch.ones(12, 12, dtype=torch.long)
    for protocol in PROTOCOLS:
        empty = evaluate_sample(gt * 2, gt, nothing, instances, 8, protocol)
        assert set(empty) == set(METRIC_NAMES) and all(math.isnan(v) for v in empty.values())
        single = evaluate_sample(gt * 2 + 1, gt, one, instances, 8, protocol)
        # One point: the alignment puts it on its label (scale 0, shift = label).
        assert single["abs_rel_glob"] == 0 and single["depth_abs_rel"] == 0
        assert single["depth_delta1"] == 1 and single["points_delta1"] == 1
        assert math.isnan(single["abs_rel_loc"])  # one grid point: the instance is skipped
        assert math.isnan(depth_metrics(gt[..., 2], -gt[..., 2], one | True, 8, protocol)["depth_abs_rel"])


def test_protocol_names_are_checked_and_moge_is_the_default(scene):
    gt, mask, instances = scene
    pred = noisy(gt, 4)
    assert evaluate_sample(pred, gt, mask, instances, 8) == evaluate_sample(pred, gt, mask, instances, 8, "moge")
    assert get_protocol(DEFAULT_PROTOCOL) is PROTOCOLS_BY_NAME["moge"]
    with pytest.raises(ValueError, match="protocol must be one of 'moge', 'surge', got 'MoGe'"):
        abs_rel_glob(pred, gt, mask, protocol="MoGe")
