"""ROE alignment: the robust (truncated-L1) scale and shift that best map a prediction onto labels.

MoGe's affine-invariant losses and metrics compare a prediction with its ground truth only after
solving

    min_{s, t}  sum_i sum_c  min(trunc, w_i * |s * src_ic + t_c - tgt_ic|)

(``trunc=None``: plain weighted L1), where the shift ``t`` is restricted to the z axis (losses), to all
three axes (metrics, local patches) or absent. The objective is piecewise linear; its minimum lies
where some residual is exactly zero. Fixing the shift by a zero residual at an *anchor* point leaves a
1-D problem in the scale, solved exactly by a sorted sweep of the objective's slope; the best anchor
wins. For a z-only shift this is the exact optimum; for an xyz shift it is the optimum over shifts
that put one point exactly on its label (MoGe's solver makes the same restriction).

The search runs without autograd; the returned scale and shift are then rebuilt from the two input
elements that define them, so gradients flow to ``src`` and ``tgt`` as through a closed form (MoGe's
behaviour). Everything is vectorised over the batch and the anchors, chunked to bound memory.

``objective`` picks how anchors are compared:

* ``"exact"`` (default): by the objective above, every element counted.
* ``"moge"``: as MoGe's ``align`` does it, for the metrics' ``"moge"`` protocol. Its 1-D solver flips
  each element by ``sign(x)``, which zeroes an element with ``x = 0`` outright, so the constant cost
  ``w |y|`` of such elements (after anchoring: a point tied with the anchor on an axis) is left out
  of the value it compares anchors by, and it takes roots ``y / max(x, 1e-7)``. With tied (quantised,
  bf16) predictions it can so prefer an anchor whose true objective is worse. Without truncation
  each anchor's root is MoGe's weighted median: the first sorted root where the slope, summed in
  that order, turns non-negative; on a flat stretch the rounding of those sums picks the end, so the
  same sums are taken (``_moge_median_rows``). Anchors of equal value
  go to the last one (MoGe's scatter leaves that order to the device; the CPU keeps the last).

Degenerate samples get the same answer under both: no element of positive weight gives scale 0 and
shift 0; a sample whose weighted points all coincide in ``src`` (one valid point, a constant
prediction) gives scale 0 and the shift that puts the best anchor on its label (the exact optimum;
MoGe's solvers raise ``IndexError`` on the first and return a scale made of label differences on the
second).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "solve_scale",
    "align_points_scale",
    "align_points_scale_z_shift",
    "align_points_scale_xyz_shift",
    "align_depth_affine",
    "alignment_objective",
    "OBJECTIVES",
]

# Elements per chunk of the anchored problems (rows x row length); bounds the sweep's temporaries.
_CHUNK_ELEMENTS = 1 << 22

OBJECTIVES = ("exact", "moge")
# MoGe's align divides by max(x, 1e-7) when it takes an element's root.
_MOGE_ROOT_EPS = 1e-7


def _argmin_by_group(values: Tensor, groups: Tensor, num_groups: int, last: bool = False) -> tuple[Tensor, Tensor]:
    """Per group: the smallest value and the first (``last``: the last) position attaining it
    (inf and -1 for empty groups)."""
    best = torch.full((num_groups,), math.inf, dtype=values.dtype, device=values.device)
    best = best.scatter_reduce(0, groups, values, reduce="amin", include_self=True)
    positions = torch.arange(values.numel(), device=values.device)
    is_best = values == best[groups]
    sentinel = -1 if last else values.numel()
    chosen = torch.full((num_groups,), sentinel, dtype=torch.long, device=values.device)
    chosen = chosen.scatter_reduce(0, groups, torch.where(is_best, positions, sentinel), reduce="amax" if last else "amin")
    return best, torch.where(chosen == sentinel, -1, chosen)


def _objective_at(scale: Tensor, x: Tensor, y: Tensor, w: Tensor, trunc: float | None) -> Tensor:
    residual = (scale[..., None] * x - y).abs_().mul_(w)
    if trunc is not None:
        residual.clamp_max_(trunc)
    return residual.sum(-1)


def _slopes_at_roots(root: Tensor, wx: Tensor, trunc: float | None) -> tuple[Tensor, Tensor, Tensor]:
    """Left and right slope of the objective at every root, by one sorted sweep per row.

    Element l contributes ``min(trunc, wx_l |a - root_l|)``: its slope is ``-wx_l`` on
    ``(root - trunc/wx, root)``, ``+wx_l`` on ``(root, root + trunc/wx)`` and 0 elsewhere. So the
    objective's slope, swept from ``a = -inf``, changes by ``-wx`` at each interval's lower end,
    ``+2 wx`` at each root and ``-wx`` at each upper end. Returns (left, right, row_total) where
    left/right are ``[R, L]`` in the elements' order.
    """
    rows, length = root.shape
    total = wx.sum(-1, keepdim=True)
    if trunc is None:  # both interval ends at infinity: the sweep starts at slope -total
        keys, steps, base = root, 2 * wx, -total
    else:
        half = trunc / torch.where(wx > 0, wx, 1.0)
        keys = torch.cat([root, root - half, root + half], dim=-1)
        steps = torch.cat([2 * wx, -wx, -wx], dim=-1)
        base = torch.zeros_like(total)
    keys, order = keys.sort(dim=-1)
    after = base + steps.gather(-1, order).cumsum(-1)  # slope just after each sorted key
    # Equal keys need no grouping: a minimum at a tied value is still found, because the slope
    # crosses zero at one of the tied roots (interval ends only lower it), and a spurious candidate
    # costs only an exact evaluation of the objective.
    right_sorted = after
    left_sorted = torch.cat([base, after[:, :-1]], dim=-1)
    positions = torch.arange(keys.shape[-1], device=keys.device).expand_as(keys)
    # Back to element order: key l < L is the root of element l.
    sorted_position = torch.empty_like(order).scatter_(-1, order, positions.contiguous())[:, :length]
    left, right = left_sorted.gather(-1, sorted_position), right_sorted.gather(-1, sorted_position)
    return left, right, total


def _solve_rows(x: Tensor, y: Tensor, w: Tensor, trunc: float | None, objective: str = "exact") -> tuple[Tensor, Tensor]:
    """Exact 1-D solve of ``min_a sum_l min(trunc, w_l |a x_l - y_l|)`` for every row of ``[R, L]``.

    Returns the objective at the optimum (``objective="moge"``: without the elements with ``x = 0``)
    and the element ``l`` with ``a = y_l / x_l``. A row without any element of positive ``w x`` has
    no root to pick: its value is the objective at ``a = 0`` (every element counted) and its element -1.
    """
    rows, length = x.shape
    sign = torch.where(x < 0, -1.0, 1.0).to(x.dtype)
    x, y = x * sign, y * sign
    if objective == "moge" and trunc is None:
        return _moge_median_rows(x, y, w)
    wx = w * x
    active = wx > 0
    divisor = x.clamp_min(_MOGE_ROOT_EPS) if objective == "moge" else x
    root = torch.where(active, y / torch.where(active, divisor, 1.0), 0.0)
    wx = torch.where(active, wx, 0.0)
    cost_weight = torch.where(x != 0, w, 0.0) if objective == "moge" else w
    left, right, total = _slopes_at_roots(root, wx, trunc)
    # A local minimum is a root where the slope turns from negative to non-negative; the tolerance
    # keeps a flat stretch (slope exactly 0 in exact arithmetic) from being missed by rounding.
    tolerance = 1e-6 * total
    is_minimum = active & (left < 0) & (right >= -tolerance)
    row_of, element_of = torch.nonzero(is_minimum, as_tuple=True)
    values = torch.empty(row_of.numel(), dtype=x.dtype, device=x.device)
    step = max(1, _CHUNK_ELEMENTS // max(length, 1))
    for start in range(0, row_of.numel(), step):
        r, e = row_of[start : start + step], element_of[start : start + step]
        values[start : start + step] = _objective_at(root[r, e], x[r], y[r], cost_weight[r], trunc)
    best, position = _argmin_by_group(values, row_of, rows)
    element = torch.where(position >= 0, element_of[position.clamp_min(0)], -1) if row_of.numel() else position
    rootless = position < 0
    if bool(rootless.any()):
        at_zero = _objective_at(torch.zeros(int(rootless.sum()), dtype=x.dtype, device=x.device), x[rootless], y[rootless], w[rootless], trunc)
        best = best.masked_scatter(rootless, at_zero)
    return best, element


def _moge_median_rows(x: Tensor, y: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """``_solve_rows`` for ``objective="moge"`` without truncation, as MoGe's ``align`` picks its root
    (``x >= 0`` already flipped): the weighted median. Elements with ``x = 0`` are zeroed (root 0, no
    weight, no cost); the roots ``y / max(x, 1e-7)`` are sorted and the first one at which the slope
    ``2 cumsum(w x) - sum(w x)``, both taken in that order, is ``>= 0`` wins. On a flat stretch of the
    objective (slope 0 between two roots) rounding in those sums decides which end that is, so they
    are the same torch reductions over the same sorted rows, not an equivalent formula. A row without
    an element of positive ``w x`` gives what the general solver gives (value at scale 0, element -1).
    """
    length = x.shape[-1]
    rootless = ~((w * x) > 0).any(-1)
    at_zero = _objective_at(torch.zeros_like(x[:, 0]), x, y, w, None)  # every element counted
    y = torch.where(x == 0, 0.0, y)
    root = y / x.clamp_min(_MOGE_ROOT_EPS)
    root, order = root.sort(dim=-1)
    wx = (x * w).gather(-1, order)
    slope = 2 * wx.cumsum(dim=-1) - wx.sum(dim=-1, keepdim=True)
    first = torch.searchsorted(slope, torch.zeros_like(slope[:, :1]), side="left").clamp_max(length - 1)
    scale = root.gather(-1, first)
    element = order.gather(-1, first)[:, 0]
    value = (w * (scale * x - y).abs()).sum(dim=-1)
    return torch.where(rootless, at_zero, value), torch.where(rootless, -1, element)


def solve_scale(x: Tensor, y: Tensor, w: Tensor, trunc: float | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """The scale ``a`` minimising ``sum_i min(trunc, w_i |a x_i - y_i|)`` over the last axis.

    Returns ``(a, objective, index)`` with ``a = y[index] / x[index]`` differentiable in ``x`` and ``y``;
    the objective is detached. Weights must be >= 0; a row without an element of positive weight and
    non-zero ``x`` gives ``a = 0`` and ``index = -1``.
    """
    x, y, w = torch.broadcast_tensors(x, y, w)
    batch_shape, length = x.shape[:-1], x.shape[-1]
    flat = [t.reshape(-1, length) for t in (x, y, w)]
    with torch.no_grad():
        objective, index = _solve_rows(*(t.detach() for t in flat), trunc)
    safe = index.clamp_min(0)[:, None]
    num, den = flat[1].gather(-1, safe)[:, 0], flat[0].gather(-1, safe)[:, 0]
    scale = torch.where(index >= 0, num / torch.where(den != 0, den, 1.0), 0.0)
    return scale.reshape(batch_shape), objective.reshape(batch_shape), index.reshape(batch_shape)


def _anchored_align(src: Tensor, tgt: Tensor, weight: Tensor, shift_axes: Tensor, trunc: float | None, objective: str):
    """Shared solver: ``src``/``tgt`` ``[B, N, C]``, ``weight`` ``[B, N]``, ``shift_axes`` ``[C]`` in {0, 1}.

    Returns differentiable ``scale [B]`` and ``shift [B, C]`` (zero where no point has positive weight).
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {', '.join(map(repr, OBJECTIVES))}, got {objective!r}")
    batch, n, channels = src.shape
    if batch == 0 or n == 0 or not bool((weight > 0).any()):
        zero = src.sum(dim=(1, 2)) * 0
        return zero, zero[:, None].expand(batch, channels) * 0
    flat_weight = weight[..., None].expand(batch, n, channels).reshape(batch, n * channels)
    with torch.no_grad():
        s, t, wt = src.detach(), tgt.detach(), flat_weight.detach()
        if bool(shift_axes.any()):
            anchor_batch, anchor_point = torch.nonzero(weight.detach() > 0, as_tuple=True)
        else:  # no shift: one problem per sample, anchored nowhere
            anchor_batch = torch.arange(batch, device=src.device)
            anchor_point = torch.zeros(batch, dtype=torch.long, device=src.device)
        values = torch.empty(anchor_batch.numel(), dtype=src.dtype, device=src.device)
        element = torch.empty(anchor_batch.numel(), dtype=torch.long, device=src.device)
        step = max(1, _CHUNK_ELEMENTS // max(n * channels, 1))
        for start in range(0, anchor_batch.numel(), step):
            b, k = anchor_batch[start : start + step], anchor_point[start : start + step]
            x = (s[b] - shift_axes * s[b, k][:, None, :]).reshape(b.numel(), -1)
            y = (t[b] - shift_axes * t[b, k][:, None, :]).reshape(b.numel(), -1)
            values[start : start + step], element[start : start + step] = _solve_rows(x, y, wt[b], trunc, objective)
        _, best = _argmin_by_group(values, anchor_batch, batch, last=objective == "moge")
        found = best >= 0
        best = best.clamp_min(0)
        anchor, elem = anchor_point[best], element[best]
        has_root = found & (elem >= 0)
        elem = elem.clamp_min(0)

    rows = torch.arange(batch, device=src.device)
    point, axis = elem // channels, elem % channels
    src_anchor, tgt_anchor = src[rows, anchor], tgt[rows, anchor]
    numerator = tgt[rows, point, axis] - shift_axes[axis] * tgt_anchor[rows, axis]
    denominator = src[rows, point, axis] - shift_axes[axis] * src_anchor[rows, axis]
    scale = numerator / torch.where(denominator != 0, denominator, 1.0)
    scale = torch.where(has_root, scale, 0.0)
    shift = shift_axes * (tgt_anchor - scale[:, None] * src_anchor)
    shift = torch.where(found[:, None], shift, 0.0)
    return scale, shift


def _check(src: Tensor, tgt: Tensor, weight: Tensor, channels: int | None) -> None:
    for name, t in (("src", src), ("tgt", tgt), ("weight", weight)):
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor")
    if src.shape != tgt.shape:
        raise ValueError(f"src and tgt must have the same shape, got {tuple(src.shape)} and {tuple(tgt.shape)}")
    if channels is not None and (src.dim() < 2 or src.shape[-1] != channels):
        raise ValueError(f"src must be [..., N, {channels}], got shape {tuple(src.shape)}")
    expected = src.shape[:-1] if channels is not None else src.shape
    if weight.shape != expected:
        raise ValueError(f"weight must have shape {tuple(expected)}, got {tuple(weight.shape)}")


def _align_points(src, tgt, weight, trunc, shift_axes, objective):
    _check(src, tgt, weight, 3)
    batch_shape, n = src.shape[:-2], src.shape[-2]
    axes = torch.tensor(shift_axes, dtype=src.dtype, device=src.device)
    scale, shift = _anchored_align(
        src.reshape(-1, n, 3), tgt.reshape(-1, n, 3), weight.reshape(-1, n).to(src.dtype), axes, trunc, objective
    )
    return scale.reshape(batch_shape), shift.reshape(*batch_shape, 3)


def align_points_scale(
    src: Tensor, tgt: Tensor, weight: Tensor, trunc: float | None = None, *, objective: str = "exact"
) -> Tensor:
    """Scale ``s`` minimising the (truncated) weighted L1 distance of ``s * src`` to ``tgt``.

    ``src``/``tgt`` ``[..., N, 3]``, ``weight`` ``[..., N]``; returns ``[...]``. ``objective``: module docstring.
    """
    return _align_points(src, tgt, weight, trunc, (0.0, 0.0, 0.0), objective)[0]


def align_points_scale_z_shift(
    src: Tensor, tgt: Tensor, weight: Tensor, trunc: float | None = None, *, objective: str = "exact"
) -> tuple[Tensor, Tensor]:
    """Scale ``s`` and z shift ``t`` minimising the (truncated) weighted L1 of ``s * src + (0, 0, t) - tgt``.

    Exact optimum. Returns ``scale [...]`` and ``shift [..., 3]`` (x and y zero). Only positive scales
    are meaningful: callers discard the rest.
    """
    return _align_points(src, tgt, weight, trunc, (0.0, 0.0, 1.0), objective)


def align_points_scale_xyz_shift(
    src: Tensor, tgt: Tensor, weight: Tensor, trunc: float | None = None, *, objective: str = "exact"
) -> tuple[Tensor, Tensor]:
    """Scale ``s`` and shift ``t`` (3-D) minimising the (truncated) weighted L1 of ``s * src + t - tgt``,
    over shifts that place one point exactly on its label (MoGe's ROE solver)."""
    return _align_points(src, tgt, weight, trunc, (1.0, 1.0, 1.0), objective)


def align_depth_affine(
    src: Tensor, tgt: Tensor, weight: Tensor, trunc: float | None = None, *, objective: str = "exact"
) -> tuple[Tensor, Tensor]:
    """Scale and shift of a depth map (``[..., N]``) minimising the (truncated) weighted L1; exact."""
    _check(src, tgt, weight, None)
    batch_shape, n = src.shape[:-1], src.shape[-1]
    axes = torch.ones(1, dtype=src.dtype, device=src.device)
    scale, shift = _anchored_align(
        src.reshape(-1, n, 1), tgt.reshape(-1, n, 1), weight.reshape(-1, n).to(src.dtype), axes, trunc, objective
    )
    return scale.reshape(batch_shape), shift.reshape(batch_shape)


def alignment_objective(
    src: Tensor, tgt: Tensor, weight: Tensor, scale: Tensor, shift: Tensor, trunc: float | None = None
) -> Tensor:
    """The objective an alignment minimises, for given ``scale [...]`` and ``shift [..., C]``."""
    residual = (scale[..., None, None] * src + shift[..., None, :] - tgt).abs() * weight[..., None]
    if trunc is not None:
        residual = residual.clamp_max(trunc)
    return residual.sum(dim=(-2, -1))
