"""Point-map normals: the surface orientation that neighbouring 3-D points induce (paper eq. 4).

For every pixel the four neighbour differences up, left, down and right (``P[i-1,j] - P[i,j]``, ...)
give four normals ``up x left``, ``left x down``, ``down x right``, ``right x up``. Each is
normalised; those whose three pixels (the centre and both neighbours) are valid are summed and the
sum normalised. A pixel with at least one valid local normal is in the returned mask.

Orientation: in OpenCV camera space (+x right, +y down, +z forward) the normals point towards the
camera, e.g. ``(0, 0, -1)`` for a fronto-parallel plane (utils3d's ``points_to_normals``, which the
released SurGe and MoGe use). The ``*_to_rgb`` helper stores ``(x, -y, -z)`` mapped from [-1, 1] to
[0, 255], so a surface facing the camera is light blue ``(127, 127, 255)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .. import validation as check
from . import checks


def point_map_normals(points: Tensor, mask: Tensor | None = None, eps: float = 1e-12) -> tuple[Tensor, Tensor]:
    """Normals [..., H, W, 3] (unit length, zero where undefined) and their mask [..., H, W].

    ``points``: a floating-point [..., H, W, 3] tensor; ``mask``: None or a bool [..., H, W] tensor
    marking valid points (non-finite points count as invalid either way); ``eps``: a finite number >= 0.
    """
    points = checks.point_map("points", points)
    mask = checks.mask_for("mask", mask, points.shape[:-1], "points")
    eps = check.non_negative("eps", eps)
    valid_points = torch.isfinite(points).all(-1)
    if mask is not None:
        valid_points = valid_points & mask
    points = torch.where(valid_points[..., None], points, torch.zeros_like(points))

    padded = F.pad(points.movedim(-1, -3), (1, 1, 1, 1)).movedim(-3, -1)  # [..., H+2, W+2, 3]
    valid = F.pad(valid_points, (1, 1, 1, 1), value=False)
    center = padded[..., 1:-1, 1:-1, :]
    shifted = {
        "up": (padded[..., :-2, 1:-1, :], valid[..., :-2, 1:-1]),
        "left": (padded[..., 1:-1, :-2, :], valid[..., 1:-1, :-2]),
        "down": (padded[..., 2:, 1:-1, :], valid[..., 2:, 1:-1]),
        "right": (padded[..., 1:-1, 2:, :], valid[..., 1:-1, 2:]),
    }
    center_valid = valid[..., 1:-1, 1:-1]
    total = torch.zeros_like(points)
    any_valid = torch.zeros_like(center_valid)
    for first, second in (("up", "left"), ("left", "down"), ("down", "right"), ("right", "up")):
        (a, a_valid), (b, b_valid) = shifted[first], shifted[second]
        local = F.normalize(torch.linalg.cross(a - center, b - center, dim=-1), dim=-1, eps=eps)
        used = center_valid & a_valid & b_valid
        total = total + torch.where(used[..., None], local, torch.zeros_like(local))
        any_valid = any_valid | used
    normals = F.normalize(total, dim=-1, eps=eps)
    return torch.where(any_valid[..., None], normals, torch.zeros_like(normals)), any_valid


def normals_to_rgb(normals: Tensor, mask: Tensor | None = None) -> Tensor:
    """uint8 [..., H, W, 3] image of normals: ``(x, -y, -z)`` from [-1, 1] to [0, 255]; 127 gray where masked out."""
    if mask is not None:
        normals = torch.where(mask[..., None], normals, torch.zeros_like(normals))
    flipped = normals * normals.new_tensor([0.5, -0.5, -0.5]) + 0.5
    return (flipped.clamp(0, 1) * 255).to(torch.uint8)  # truncation, as the released colouring
