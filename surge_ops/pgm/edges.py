"""Occlusion boundaries of a ground-truth point map, the ``edge_mask`` of :func:`pgm_loss`.

A pixel is on an occlusion boundary when the depth ratio ``max(z_a / z_b, z_b / z_a)`` to any valid
4-neighbour exceeds ``threshold``. Both pixels of such a pair are marked, so every pair that spans a
depth jump leaves the loss. The default, 1.04, is MoGe's relative tolerance 0.04 (the ``rtol`` its
inference scripts give ``depth_map_edge``) written as a ratio: MoGe marks a pixel when the depth range
of its window exceeds ``rtol`` times its own depth, which for a two-pixel window is the ratio rule
above up to which endpoint's depth divides. Unlike MoGe's 3 x 3 window we look at the 4 neighbours the
loss pairs with: a diagonal jump ends no pair of the loss.

Non-positive or non-finite depths are treated as invalid (a ratio of them means nothing).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .. import _checks
from .. import _validation as check
from .._validation import InvalidType, InvalidValue

DEFAULT_THRESHOLD = 1.04


def _jumps(z0: Tensor, z1: Tensor, ok0: Tensor, ok1: Tensor, threshold: float) -> Tensor:
    """Pairs of valid pixels whose depth ratio exceeds ``threshold`` (compared without division)."""
    near, far = torch.minimum(z0, z1), torch.maximum(z0, z1)
    return ok0 & ok1 & (far > threshold * near)


@torch.no_grad()
def occlusion_edges(gt: Tensor, valid: Tensor, threshold: float = DEFAULT_THRESHOLD) -> Tensor:
    """Bool ``[B, H, W]``: valid pixels with a valid 4-neighbour more than ``threshold`` times deeper or nearer.

    ``gt`` is a point map ``[B, H, W, 3]`` (its z channel is the depth) or a depth map ``[B, H, W]``;
    ``valid`` is bool ``[B, H, W]``; ``threshold``, a finite number > 1, is the depth ratio (1.04 = MoGe's
    rtol 0.04).
    """
    _checks.floating(gt, "gt")
    if gt.dim() == 4 and gt.shape[-1] == 3:
        depth = gt[..., 2]
    elif gt.dim() == 3:
        depth = gt
    else:
        raise InvalidValue("gt", "must be a point map [B, H, W, 3] or a depth map [B, H, W]", shown=f"shape {tuple(gt.shape)}")
    if not isinstance(valid, Tensor) or valid.dtype != torch.bool:
        raise InvalidType("valid", "must be a bool tensor", shown=f"{getattr(valid, 'dtype', type(valid).__name__)}")
    if valid.shape != depth.shape or valid.device != depth.device:
        raise InvalidValue("valid", f"must be [B, H, W] = {tuple(depth.shape)} on {depth.device}",
                           shown=f"{tuple(valid.shape)} on {valid.device}")
    threshold = check.in_range("threshold", threshold, 1, math.inf, inclusive=False)
    depth = depth.float()
    ok = valid & torch.isfinite(depth) & (depth > 0)
    depth = torch.where(ok, depth, 1.0)
    horizontal = _jumps(depth[:, :, :-1], depth[:, :, 1:], ok[:, :, :-1], ok[:, :, 1:], threshold)
    vertical = _jumps(depth[:, :-1], depth[:, 1:], ok[:, :-1], ok[:, 1:], threshold)
    edges = torch.zeros_like(ok)
    edges[:, :, :-1] |= horizontal
    edges[:, :, 1:] |= horizontal
    edges[:, :-1] |= vertical
    edges[:, 1:] |= vertical
    return edges
