"""Camera geometry: view-plane UV, batched focal/shift recovery on exact point maps, normals."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from tests.seeding import fresh_seed
from surge.geometry import (
    IllPosedMapWarning,
    depth_to_points,
    focal_to_intrinsics,
    fov_x_to_focal,
    intrinsics_to_fov,
    normalized_view_plane_uv,
    normals_to_rgb,
    point_map_normals,
    recover_focal_shift,
)
from surge.geometry.camera import RUNAWAY_SHIFT_RATIO, focal_shift_problem, solve_focal_shift


@pytest.mark.parametrize("width, height", [(7, 5), (16, 16), (3, 11)])
def test_view_plane_uv_is_pixel_centres_on_the_half_diagonal(width, height):
    uv = normalized_view_plane_uv(width, height, dtype=torch.float64)
    diagonal = math.hypot(width, height)
    j, i = np.meshgrid(np.arange(width), np.arange(height))
    expected_u = (2 * (j + 0.5) / width - 1) * width / diagonal
    expected_v = (2 * (i + 0.5) / height - 1) * height / diagonal
    np.testing.assert_allclose(uv[..., 0].numpy(), expected_u, atol=1e-12)
    np.testing.assert_allclose(uv[..., 1].numpy(), expected_v, atol=1e-12)
    stretched = normalized_view_plane_uv(width, height, aspect_ratio=2.0, dtype=torch.float64)
    assert math.isclose(stretched[0, -1, 0].item(), 2 / math.sqrt(5) * (width - 1) / width, rel_tol=1e-12)


def synthetic_point_map(batch, height, width, focal, seed=0):
    """An exact pinhole point map of a random positive depth map (float64) with its intrinsics."""
    generator = torch.Generator().manual_seed(fresh_seed(seed))
    depth = 1.5 + torch.rand(batch, height, width, generator=generator, dtype=torch.float64) * 3
    intrinsics = focal_to_intrinsics(torch.as_tensor(focal, dtype=torch.float64), width / height)
    return depth_to_points(depth, intrinsics), intrinsics


def projection_cost(uv, xyz, shift, focal=None):
    """MoGe's objective in float64 numpy, focal profiled out if not given."""
    p = xyz[:, :2] / (xyz[:, 2:] + shift)
    f = (p * uv).sum() / (p * p).sum() if focal is None else focal
    return ((f * p - uv) ** 2).sum()


@pytest.mark.parametrize("focal, shift", [(0.6, 1.2), (1.4, -0.8), (3.0, 0.0), (0.9, 4.0)])
def test_recovers_focal_and_shift_of_exact_maps(focal, shift):
    points, _ = synthetic_point_map(3, 48, 64, [focal, focal * 1.1, focal * 0.9])
    points[..., 2] -= shift  # what the network predicts: correct up to a z shift
    got_focal, got_shift = recover_focal_shift(points.float())
    expected_focal = torch.tensor([focal, focal * 1.1, focal * 0.9])
    torch.testing.assert_close(got_focal, expected_focal, rtol=1e-3, atol=0)  # well inside the 1% asked for
    torch.testing.assert_close(got_shift, torch.full((3,), float(shift)), rtol=1e-3, atol=1e-3)


def test_scale_does_not_change_focal_and_scales_shift():
    points, _ = synthetic_point_map(1, 40, 30, 1.1)
    points[..., 2] -= 0.7
    focal, shift = recover_focal_shift(points)
    focal_scaled, shift_scaled = recover_focal_shift(points * 5)
    torch.testing.assert_close(focal_scaled, focal, rtol=1e-6, atol=0)
    torch.testing.assert_close(shift_scaled, shift * 5, rtol=1e-6, atol=0)


def test_known_focal_recovers_shift_only():
    points, _ = synthetic_point_map(2, 32, 32, 0.8)
    points[..., 2] += 0.5
    focal, shift = recover_focal_shift(points, focal=torch.tensor([0.8, 0.8], dtype=torch.float64))
    torch.testing.assert_close(focal, torch.tensor([0.8, 0.8], dtype=torch.float64))
    torch.testing.assert_close(shift, torch.tensor([-0.5, -0.5], dtype=torch.float64), rtol=0, atol=1e-6)


def test_mask_excludes_garbage_pixels():
    points, _ = synthetic_point_map(1, 64, 64, 1.2)
    points[..., 2] -= 1.0
    mask = torch.ones(1, 64, 64, dtype=torch.bool)
    mask[:, 10:30, 5:50] = False
    points[~mask] = torch.tensor([float("nan"), 1e6, -3.0], dtype=torch.float64)
    focal, shift = recover_focal_shift(points, mask=mask)
    assert math.isclose(focal.item(), 1.2, rel_tol=1e-4) and math.isclose(shift.item(), 1.0, rel_tol=1e-4)
    focal, shift = recover_focal_shift(points, mask=torch.zeros_like(mask))
    assert (focal.item(), shift.item()) == (1.0, 0.0)  # MoGe's answer with fewer than 2 valid pixels


@pytest.mark.slow
def test_noisy_maps_reach_the_least_squares_optimum():
    """On inexact maps the answer is the minimiser of MoGe's objective: no shift does better, checked
    on a dense grid in float64 (and against scipy's solver where scipy is installed)."""
    points, _ = synthetic_point_map(2, 64, 64, 1.0)
    points = points + torch.randn_like(points) * 0.05
    points[..., 2] -= 0.4
    focal, shift = recover_focal_shift(points)
    uv = normalized_view_plane_uv(64, 64, dtype=torch.float64).reshape(-1, 2).numpy()
    for b in range(2):
        xyz = points[b].reshape(-1, 3).numpy()
        best = projection_cost(uv, xyz, shift[b].item())
        grid = np.linspace(shift[b].item() - 1, shift[b].item() + 1, 2001)
        assert best <= min(projection_cost(uv, xyz, s) for s in grid) * (1 + 1e-9)
        p = xyz[:, :2] / (xyz[:, 2:] + shift[b].item())
        assert math.isclose(focal[b].item(), (p * uv).sum() / (p * p).sum(), rel_tol=1e-9)
        try:
            from scipy.optimize import least_squares
        except ImportError:
            continue

        def residual(s):
            q = xyz[:, :2] / (xyz[:, 2:] + s)
            return (((q * uv).sum() / (q * q).sum()) * q - uv).ravel()

        reference = least_squares(residual, x0=0.0, method="lm", xtol=1e-12, ftol=1e-12).x[0]
        assert math.isclose(shift[b].item(), reference, rel_tol=1e-5, abs_tol=1e-6)


def view_plane_map(height, width, xy_of_uv, depth):
    """A point map whose xy is ``xy_of_uv(uv)`` at the given depth map (float64)."""
    uv = normalized_view_plane_uv(width, height, dtype=torch.float64)
    return torch.cat([xy_of_uv(uv), depth[..., None]], -1)


def profiled_cost(points, shift):
    """MoGe's objective with the best focal for ``shift`` (float64 numpy, every pixel)."""
    height, width = points.shape[:2]
    uv = normalized_view_plane_uv(width, height, dtype=torch.float64).reshape(-1, 2).numpy()
    xyz = points.reshape(-1, 3).numpy()
    return projection_cost(uv, xyz, shift), (lambda p: (p * uv).sum() / (p * p).sum())(xyz[:, :2] / (xyz[:, 2:] + shift))


def test_fronto_parallel_plane_keeps_the_start_with_a_warning():
    # Constant z: every shift fits exactly, with a focal that grows with it. The start (0) is kept,
    # with the focal that is exact there; the well-posed map of the batch is untouched.
    plane = view_plane_map(48, 64, lambda uv: uv * 2.5 / 1.3, torch.full((48, 64), 2.5, dtype=torch.float64))
    assert max(profiled_cost(plane, s)[0] for s in (-2.0, 0.0, 5.0, 1e3)) < 1e-20  # flat: the problem is ill-posed
    exact, _ = synthetic_point_map(1, 48, 64, 0.9)
    exact[..., 2] -= 0.6
    for dtype in (torch.float64, torch.float32):
        with pytest.warns(IllPosedMapWarning, match="1 of 2 point maps"):
            focal, shift = recover_focal_shift(torch.cat([plane[None], exact]).to(dtype))
        assert shift[0] == 0 and float(focal[0]) == pytest.approx(1.3, rel=1e-6)
        assert float(shift[1]) == pytest.approx(0.6, rel=1e-4) and float(focal[1]) == pytest.approx(0.9, rel=1e-4)


def test_map_with_its_optimum_at_infinity_is_bounded_with_a_warning():
    # Orthographic-looking: xy proportional to uv whatever z is. The objective falls towards an infinite
    # shift (an ever longer lens), where MoGe's solver stops wherever its ftol says.
    g = torch.Generator().manual_seed(fresh_seed(11))
    ortho = view_plane_map(64, 64, lambda uv: 0.8 * uv, 1 + torch.rand(64, 64, generator=g, dtype=torch.float64))  # 64 x 64: no resampling
    costs = [profiled_cost(ortho, s)[0] for s in (0.0, 10.0, 1e3, 1e5)]
    assert all(a > b for a, b in zip(costs, costs[1:]))
    with pytest.warns(IllPosedMapWarning, match="1 of 1 point maps"):
        focal, shift = recover_focal_shift(ortho[None])
    assert shift.item() == 0 and focal.item() == pytest.approx(profiled_cost(ortho, 0.0)[1], rel=1e-9)


def test_random_maps_give_bounded_answers():
    # A noisy pinhole map is well posed (no warning; the least-squares optimum is tested above). Random
    # points are no pinhole view at all: every answer stays bounded and in front of the camera, and one
    # that is not flagged (a flagged map keeps the start, 0) has a positive focal and fits no worse
    # than the start.
    well_posed, _ = synthetic_point_map(1, 32, 40, 1.2, seed=5)
    well_posed = well_posed + 0.02 * torch.randn(well_posed.shape, generator=torch.Generator().manual_seed(fresh_seed(6)), dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllPosedMapWarning)
        recover_focal_shift(well_posed)
    g = torch.Generator().manual_seed(fresh_seed(12))
    noise = torch.randn(6, 64, 64, 3, generator=g, dtype=torch.float64)  # 64 x 64: no resampling
    noise[..., 2] = noise[..., 2].abs() + 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IllPosedMapWarning)
        focal, shift = recover_focal_shift(noise)
    z = noise[..., 2].reshape(6, -1)
    assert torch.isfinite(focal).all() and torch.isfinite(shift).all()
    assert (shift.abs() <= RUNAWAY_SHIFT_RATIO * z.abs().amax(-1)).all() and (z.amin(-1) + shift > 0).all()
    for b in torch.nonzero(shift != 0)[:, 0].tolist():
        assert focal[b] > 0
        assert profiled_cost(noise[b], shift[b].item())[0] <= profiled_cost(noise[b], 0.0)[0] * (1 + 1e-12)


def test_solve_reads_nothing_on_the_host_and_flags_what_recover_warns_about():
    # SurGe.infer captures solve_focal_shift as a CUDA graph, where a host read fails the capture: on
    # meta tensors (no values at all) any such read raises.
    meta = [torch.empty(shape, dtype=torch.float64, device="meta") for shape in ((3, 64, 3), (3, 64, 2), (3, 64))]
    for focal in (None, torch.empty(3, dtype=torch.float64, device="meta")):
        outputs = solve_focal_shift(*meta, focal)
        assert [tuple(t.shape) for t in outputs] == [(3,)] * 3 and outputs[2].dtype == torch.bool
    # Its flags are the maps recover_focal_shift warns about, and its answers are recover's.
    plane = view_plane_map(32, 40, lambda uv: uv * 2.0, torch.full((32, 40), 2.0, dtype=torch.float64))
    exact, _ = synthetic_point_map(1, 32, 40, 1.1, seed=13)
    exact[..., 2] -= 0.3
    maps = torch.cat([exact, plane[None], exact * 2])
    focal, shift, ill_posed = solve_focal_shift(*focal_shift_problem(maps))
    assert ill_posed.tolist() == [False, True, False]
    with pytest.warns(IllPosedMapWarning, match="1 of 3 point maps"):
        recovered = recover_focal_shift(maps)
    torch.testing.assert_close(recovered, (focal, shift), rtol=0, atol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllPosedMapWarning)
        recover_focal_shift(maps[[0, 2]])


def test_intrinsics_and_fov_conventions():
    aspect = 4 / 3
    focal = fov_x_to_focal(70.0, aspect)
    K = focal_to_intrinsics(focal, aspect)
    fov_x, fov_y = intrinsics_to_fov(K)
    assert math.isclose(math.degrees(fov_x.item()), 70.0, rel_tol=1e-6)
    assert math.isclose(math.tan(fov_y.item() / 2) * aspect, math.tan(fov_x.item() / 2), rel_tol=1e-6)
    assert K[0, 2].item() == K[1, 2].item() == 0.5


def test_depth_to_points_reprojects_to_pixel_centres():
    points, K = synthetic_point_map(1, 6, 9, 1.3)
    projected = points[..., :2] / points[..., 2:] * torch.stack([K[0, 0], K[1, 1]]) + 0.5
    j, i = torch.meshgrid(torch.arange(9.0), torch.arange(6.0), indexing="xy")
    torch.testing.assert_close(projected[0, ..., 0], ((j + 0.5) / 9).double())
    torch.testing.assert_close(projected[0, ..., 1], ((i + 0.5) / 6).double())


def plane_points(normal, offset, height=12, width=16, focal=1.0):
    """Points of the plane n . X = offset seen by a pinhole camera (exact ray intersection)."""
    K = focal_to_intrinsics(torch.tensor(focal, dtype=torch.float64), width / height)
    rays = depth_to_points(torch.ones(height, width, dtype=torch.float64), K)
    n = torch.tensor(normal, dtype=torch.float64)
    return rays * (offset / (rays @ n))[..., None]


@pytest.mark.parametrize("normal", [(0.0, 0.0, -1.0), (0.3, -0.2, -0.9), (-0.5, 0.1, -0.6)])
def test_normals_of_a_plane_face_the_camera(normal):
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    points = plane_points(n.tolist(), -2.0)
    normals, mask = point_map_normals(points)
    assert mask.all()
    torch.testing.assert_close(normals, n.expand_as(normals), rtol=0, atol=1e-9)


def test_invalid_neighbours_are_excluded():
    points = plane_points([0.0, 0.0, -1.0], -1.0)
    mask = torch.ones(12, 16, dtype=torch.bool)
    mask[4, 5] = False
    points[4, 5] = torch.tensor([float("nan"), float("inf"), 7.0], dtype=torch.float64)
    mask[8, 8] = False
    points[8, 8] += 5.0  # a wild but masked point
    normals, valid = point_map_normals(points, mask)
    assert not valid[4, 5] and not valid[8, 8]
    assert valid[4, 4] and valid[3, 5] and valid[8, 9]
    assert torch.isfinite(normals).all()
    torch.testing.assert_close(normals[valid], torch.tensor([0.0, 0, -1], dtype=torch.float64).expand(int(valid.sum()), 3))
    isolated = torch.zeros(12, 16, dtype=torch.bool)
    isolated[5, 5] = True
    normals, valid = point_map_normals(points, isolated)
    assert not valid.any() and (normals == 0).all()


def test_normals_average_the_four_cross_products():
    points = torch.randn(1, 3, 3, 3, dtype=torch.float64)
    normals, valid = point_map_normals(points)
    c = points[0, 1, 1]
    up, left, down, right = points[0, 0, 1] - c, points[0, 1, 0] - c, points[0, 2, 1] - c, points[0, 1, 2] - c
    local = [torch.linalg.cross(a, b) for a, b in ((up, left), (left, down), (down, right), (right, up))]
    total = sum(v / v.norm() for v in local)
    torch.testing.assert_close(normals[0, 1, 1], total / total.norm())
    corner = torch.linalg.cross(points[0, 1, 0] - points[0, 0, 0], points[0, 0, 1] - points[0, 0, 0])
    torch.testing.assert_close(normals[0, 0, 0], corner / corner.norm())  # only down x right exists there
    assert valid.all()


def test_normal_colours():
    rgb = normals_to_rgb(torch.tensor([[[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]]), torch.tensor([[True, False]]))
    assert rgb.tolist() == [[[127, 127, 255], [127, 127, 127]]]
