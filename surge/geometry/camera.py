"""Camera conventions shared by the model, inference, losses and metrics.

Conventions (MoGe's, which the released SurGe uses):

* Camera space is OpenCV's: +x right, +y down, +z forward.
* ``normalized_view_plane_uv`` puts the image on the view plane with its half diagonal equal to 1:
  the left-top pixel centre sits near ``(-W / diag, -H / diag)``. A pinhole camera then maps a
  point to ``uv = focal * (x, y) / z`` where ``focal`` is relative to the half image diagonal.
* Intrinsics are *normalised*: ``fx``, ``cx`` in units of the image width, ``fy``, ``cy`` in units of
  the image height, so pixel centres are ``u = (j + 0.5) / W``, ``v = (i + 0.5) / H``.
"""

from __future__ import annotations

import math
import warnings

import torch
import torch.nn.functional as F
from torch import Tensor

from .. import validation as check
from . import checks


def normalized_view_plane_uv(
    width: int,
    height: int,
    aspect_ratio: float | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """[height, width, 2] view-plane coordinates of the pixel centres (u right, v down).

    ``aspect_ratio`` (width / height) defaults to the grid's own; the decoder passes the *image's*
    so that every stage of a non-square token grid sees the same geometry.
    """
    if aspect_ratio is None:
        aspect_ratio = width / height
    span_x = aspect_ratio / (1 + aspect_ratio**2) ** 0.5
    span_y = 1 / (1 + aspect_ratio**2) ** 0.5
    u = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, width, dtype=dtype, device=device)
    v = torch.linspace(-span_y * (height - 1) / height, span_y * (height - 1) / height, height, dtype=dtype, device=device)
    v_grid, u_grid = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([u_grid, v_grid], dim=-1)


def fov_x_to_focal(fov_x_degrees: float | Tensor, aspect_ratio: float, like: Tensor | None = None) -> Tensor:
    """Focal relative to the half diagonal, from a horizontal field of view in degrees."""
    fov = torch.as_tensor(fov_x_degrees, dtype=like.dtype if like is not None else None,
                          device=like.device if like is not None else None)
    return aspect_ratio / (1 + aspect_ratio**2) ** 0.5 / torch.tan(torch.deg2rad(fov) / 2)


def focal_to_intrinsics(focal: Tensor, aspect_ratio: float) -> Tensor:
    """Normalised intrinsics [..., 3, 3] (principal point at the image centre) from the
    half-diagonal focal of :func:`recover_focal_shift`."""
    diagonal_over_height = (1 + aspect_ratio**2) ** 0.5
    fx = focal / 2 * diagonal_over_height / aspect_ratio
    fy = focal / 2 * diagonal_over_height
    half = torch.full_like(fx, 0.5)
    return intrinsics_from_focal_center(fx, fy, half, half)


def intrinsics_from_focal_center(fx: Tensor, fy: Tensor, cx: Tensor, cy: Tensor) -> Tensor:
    """OpenCV intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` of shape [..., 3, 3]."""
    fx, fy, cx, cy = torch.broadcast_tensors(*(torch.as_tensor(t) for t in (fx, fy, cx, cy)))
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [fx, zero, cx, zero, fy, cy, zero, zero, one]
    return torch.stack(rows, dim=-1).unflatten(-1, (3, 3))


def intrinsics_to_fov(intrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """(fov_x, fov_y) in radians from normalised intrinsics."""
    return 2 * torch.atan(0.5 / intrinsics[..., 0, 0]), 2 * torch.atan(0.5 / intrinsics[..., 1, 1])


def pixel_center_uv(height: int, width: int, dtype=None, device=None) -> Tensor:
    """[height, width, 2] normalised pixel centres ``((j + 0.5) / W, (i + 0.5) / H)``."""
    u = (torch.arange(width, dtype=dtype, device=device) + 0.5) / width
    v = (torch.arange(height, dtype=dtype, device=device) + 0.5) / height
    v_grid, u_grid = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([u_grid, v_grid], dim=-1)


def depth_to_points(depth: Tensor, intrinsics: Tensor) -> Tensor:
    """Unprojects a depth map [..., H, W] with normalised intrinsics [..., 3, 3] to points [..., H, W, 3]
    (floating-point tensors; the intrinsics' leading dims broadcast with the depth's)."""
    depth = checks.floating_tensor("depth", depth, "[..., H, W]", 2)
    intrinsics = checks.intrinsics_for("intrinsics", intrinsics, depth.shape[:-2])
    height, width = depth.shape[-2:]
    uv = pixel_center_uv(height, width, dtype=depth.dtype, device=depth.device)
    K = intrinsics.to(depth.dtype)[..., None, None, :, :]
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    x = (uv[..., 0] - cx) / fx * depth
    y = (uv[..., 1] - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


def points_to_depth(points: Tensor) -> Tensor:
    """The depth map [..., H, W] of a camera-space point map: its z coordinate."""
    return points[..., 2].clone()


class IllPosedMapWarning(RuntimeWarning):
    """A point map does not determine its focal and shift; ``recover_focal_shift`` kept its start."""


# The shift search counts as running away when it ends further from its start than this many times
# the map's largest |z|: the objective keeps falling towards an infinite shift (an ever longer lens).
RUNAWAY_SHIFT_RATIO = 1e3
# The objective counts as flat when its Gauss-Newton curvature at the start, times (largest |z|)^2,
# is below this fraction of sum |uv|^2: moving the shift by the map's own depth changes nothing.
FLAT_CURVATURE = 1e-12
# The search ended against the pole when the nearest depth is below this fraction of the largest |z|.
POLE_MARGIN = 1e-6


def recover_focal_shift(
    points: Tensor,
    mask: Tensor | None = None,
    focal: Tensor | None = None,
    downsample_size: tuple[int, int] = (64, 64),
    iterations: int = 30,
) -> tuple[Tensor, Tensor]:
    """Focal (relative to the half diagonal) and z shift that make ``points`` a pinhole point map.

    Solves MoGe's problem ``min_{f, s} sum |f * xy / (z + s) - uv|^2`` over the pixels of the
    (nearest-)downsampled map, ``uv`` from :func:`normalized_view_plane_uv`. For a fixed shift the
    optimal focal is closed-form, so the search is over the shift only; MoGe runs scipy's
    Levenberg-Marquardt from ``s = 0`` image by image on the CPU, here the same damped Gauss-Newton
    iteration runs for the whole batch at once in float64 on the points' device (it starts just
    above ``-min(z)`` instead of 0 when some z <= 0, and converges tighter than MoGe's ``ftol=1e-3``).
    With ``focal`` given ([...]) only the shift is solved. Maps with fewer than 2 valid pixels get
    focal 1 and shift 0, as MoGe's.

    The search stays where every depth ``z + s`` is positive (MoGe's can step past the pole). A map
    is ill-posed, and keeps the start (0 where every z > 0) with the focal that fits it best (or the
    given one), when its objective is flat in the shift (a fronto-parallel plane: every shift fits,
    with a focal that grows with it; ``FLAT_CURVATURE``), when the search runs further than
    ``RUNAWAY_SHIFT_RATIO`` times the largest |z| from its start (the optimum is at an infinite
    shift: an orthographic-looking map), when it ends against the pole (``POLE_MARGIN``) or when no
    positive focal fits (a map that is no pinhole view at all, whose start focal can be <= 0 too).
    An ``IllPosedMapWarning`` says how many maps of the call were.

    points: [..., H, W, 3] floating point, H and W >= 2 (one pixel fixes no focal); mask: None or
    [..., H, W] bool; focal: None or positive finite values broadcasting to [...]; downsample_size: a
    pair of ints >= 2; iterations: an int >= 1. Returns (focal [...], shift [...]) in points' dtype.
    """
    points = checks.point_map("points", points, min_side=2)
    checks.mask_for("mask", mask, points.shape[:-1], "points")
    check.sequence("downsample_size", downsample_size, check.at_least(2), length=2)
    check.integer_at_least("iterations", iterations, 1)
    checks.focal_for("focal", focal, points.shape[:-3])
    batch_shape = points.shape[:-3]
    solved_focal, shift, ill_posed = solve_focal_shift(*focal_shift_problem(points, mask, focal, downsample_size), iterations)
    warn_if_ill_posed(ill_posed)
    return solved_focal.to(points.dtype).reshape(batch_shape), shift.to(points.dtype).reshape(batch_shape)


def focal_shift_problem(
    points: Tensor, mask: Tensor | None = None, focal: Tensor | None = None, downsample_size: tuple[int, int] = (64, 64)
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """The inputs of :func:`solve_focal_shift` for ``points`` [..., H, W, 3]: the downsampled points
    [N, P, 3], their view-plane targets [N, P, 2] and weights [N, P] (float64), and the fixed focal [N]
    or None. Their shapes depend on ``downsample_size`` only, not on the image's."""
    height, width = points.shape[-3:-1]
    flat = points.reshape(-1, height, width, 3)
    uv = normalized_view_plane_uv(width, height, dtype=points.dtype, device=points.device)

    points_lr = F.interpolate(flat.permute(0, 3, 1, 2), downsample_size, mode="nearest").permute(0, 2, 3, 1)
    uv_lr = F.interpolate(uv.permute(2, 0, 1)[None], downsample_size, mode="nearest")[0].permute(1, 2, 0)
    if mask is None:
        weight = torch.ones(points_lr.shape[:-1], dtype=torch.float64, device=points.device)
    else:
        mask_lr = F.interpolate(mask.reshape(-1, 1, height, width).float(), downsample_size, mode="nearest")[:, 0] > 0
        weight = mask_lr.to(torch.float64)

    xyz = points_lr.reshape(points_lr.shape[0], -1, 3).to(torch.float64)
    target = uv_lr.reshape(1, -1, 2).to(torch.float64).expand(xyz.shape[0], -1, -1)
    weight = weight.reshape(xyz.shape[0], -1)
    fixed_focal = None if focal is None else focal.reshape(-1).to(torch.float64).expand(xyz.shape[0])
    return xyz, target, weight, fixed_focal


def solve_focal_shift(xyz: Tensor, target: Tensor, weight: Tensor, fixed_focal: Tensor | None,
                      iterations: int = 30) -> tuple[Tensor, Tensor, Tensor]:
    """(focal [N], shift [N], ill_posed [N] bool) in float64 from :func:`focal_shift_problem`'s tensors.

    Tensor operations only, no host synchronisation (``SurGe.infer`` replays it as a CUDA graph), so
    it does not warn itself: an ill-posed map gets its bounded answer (:func:`recover_focal_shift`)
    and its flag, which the caller hands to :func:`warn_if_ill_posed` outside any capture."""
    # Invalid pixels may hold NaN/inf: zero them so they cannot poison the sums.
    weight = torch.where(torch.isfinite(xyz).all(-1), weight, torch.zeros_like(weight))
    xyz = torch.where(weight[..., None] > 0, xyz, torch.ones_like(xyz))

    z_min, z_max, z_scale = _depth_extent(xyz, weight)
    start = _start_shift(z_min, z_max)
    shift = _solve_shift(xyz, target, weight, fixed_focal, iterations, start, z_min)
    solved_focal = _optimal_focal(xyz, target, weight, shift) if fixed_focal is None else fixed_focal
    degenerate = weight.sum(-1) < 2
    ill_posed = ~degenerate & (
        _is_flat(xyz, target, weight, fixed_focal, start, z_scale)
        | ~((shift - start).abs() <= RUNAWAY_SHIFT_RATIO * z_scale)  # also catches nan
        | ~(z_min + shift > POLE_MARGIN * z_scale)
        | ~(solved_focal > 0)
    )
    shift = torch.where(ill_posed, start, shift)
    if fixed_focal is None:  # the best focal at the start where the map is ill-posed (unchanged elsewhere)
        solved_focal = torch.where(ill_posed, _optimal_focal(xyz, target, weight, shift), solved_focal)

    shift = torch.where(degenerate, torch.zeros_like(shift), shift)
    solved_focal = torch.where(degenerate, torch.ones_like(solved_focal), solved_focal)
    return solved_focal, shift, ill_posed


def warn_if_ill_posed(ill_posed: Tensor) -> None:
    """An ``IllPosedMapWarning`` saying how many of the maps flagged by :func:`solve_focal_shift` were
    ill-posed (none: no warning). Reads the flags on the host."""
    count = int(ill_posed.sum())
    if count:
        warnings.warn(
            f"recover_focal_shift: {count} of {ill_posed.numel()} point maps do not determine "
            "their focal and shift (a flat objective, an optimum at an infinite shift or at the pole, or no "
            "positive focal); they keep the search's start (shift 0 where every z > 0) and its best focal",
            IllPosedMapWarning, stacklevel=3,
        )


def _projection(xyz: Tensor, weight: Tensor, shift: Tensor) -> tuple[Tensor, Tensor]:
    """p = xy / (z + s) and its derivative in s, both [N, P, 2]; zero where the weight is."""
    depth = xyz[..., 2:] + shift[:, None, None]
    projected = xyz[..., :2] / depth
    derivative = -projected / depth
    valid = weight[..., None] > 0
    return torch.where(valid, projected, 0.0), torch.where(valid, derivative, 0.0)


def _optimal_focal(xyz: Tensor, target: Tensor, weight: Tensor, shift: Tensor) -> Tensor:
    p, _ = _projection(xyz, weight, shift)
    w = weight[..., None]
    return (w * p * target).sum((1, 2)) / (w * p * p).sum((1, 2)).clamp_min(1e-30)


def _residual_and_jacobian(xyz, target, weight, shift, fixed_focal):
    """Weighted residuals r(s) and dr/ds, each [N, P, 2], with the focal profiled out if not fixed."""
    p, dp = _projection(xyz, weight, shift)
    w = weight[..., None]
    if fixed_focal is not None:
        f, df = fixed_focal[:, None, None], torch.zeros_like(fixed_focal)[:, None, None]
    else:
        a = (w * p * target).sum((1, 2))
        b = (w * p * p).sum((1, 2)).clamp_min(1e-30)
        da = (w * dp * target).sum((1, 2))
        db = 2 * (w * p * dp).sum((1, 2))
        f = (a / b)[:, None, None]
        df = ((da * b - a * db) / b**2)[:, None, None]
    sqrt_w = w.sqrt()
    return sqrt_w * (f * p - target), sqrt_w * (df * p + f * dp)


def _cost(xyz, target, weight, shift, fixed_focal) -> Tensor:
    r, _ = _residual_and_jacobian(xyz, target, weight, shift, fixed_focal)
    cost = r.square().sum((1, 2))
    return torch.where(torch.isfinite(cost), cost, torch.full_like(cost, math.inf))


def _depth_extent(xyz: Tensor, weight: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The smallest and largest valid z and the largest valid |z| (the map's depth scale) per map."""
    valid = weight > 0
    z = xyz[..., 2]
    z_min, z_max = torch.where(valid, z, math.inf).amin(-1), torch.where(valid, z, -math.inf).amax(-1)
    return z_min, z_max, torch.where(valid, z.abs(), 0.0).amax(-1).clamp_min(1e-30)


def _start_shift(z_min: Tensor, z_max: Tensor) -> Tensor:
    """MoGe starts at s = 0. Where some z <= 0 that start sits behind the pole at z + s = 0 that walls
    off the valid basin (every depth positive), so start just inside it instead."""
    margin = 0.01 * (z_max - z_min).clamp_min(1e-6)
    return torch.where(torch.isfinite(z_min) & (z_min <= 0), -z_min + margin, torch.zeros_like(z_min))


def _is_flat(xyz, target, weight, fixed_focal, start: Tensor, z_scale: Tensor) -> Tensor:
    """Whether moving the shift by the map's depth scale leaves the objective unchanged (``FLAT_CURVATURE``)."""
    _, jacobian = _residual_and_jacobian(xyz, target, weight, start, fixed_focal)
    curvature = jacobian.square().sum((1, 2)) * z_scale.square()
    return ~(curvature > FLAT_CURVATURE * (weight[..., None] * target.square()).sum((1, 2)))


def _solve_shift(xyz, target, weight, fixed_focal, iterations: int, start: Tensor, z_min: Tensor) -> Tensor:
    """Levenberg-Marquardt on the 1-D shift from ``start``, every map of the batch in lockstep, never
    past the pole (``z_min + s > 0``)."""
    shift = start
    damping = torch.full_like(shift, 1e-3)
    cost = _cost(xyz, target, weight, shift, fixed_focal)
    for _ in range(iterations):
        r, jac = _residual_and_jacobian(xyz, target, weight, shift, fixed_focal)
        gradient = (jac * r).sum((1, 2))
        hessian = jac.square().sum((1, 2))
        step = -gradient / (hessian * (1 + damping) + 1e-30)
        step = torch.where(torch.isfinite(step), step, torch.zeros_like(step))
        candidate = shift + step
        candidate_cost = _cost(xyz, target, weight, candidate, fixed_focal)
        better = (candidate_cost < cost) & (z_min + candidate > 0)
        shift = torch.where(better, candidate, shift)
        cost = torch.where(better, candidate_cost, cost)
        damping = torch.where(better, damping * 0.1, damping * 10).clamp(1e-12, 1e12)
    return shift
