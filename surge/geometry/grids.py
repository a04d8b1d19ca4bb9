"""Alignment grids: which source pixel stands for each cell of a coarse h x w grid over a masked map.

ROE alignments cost ``anchors x points``, so the losses and metrics solve them on a coarse grid of
the valid pixels instead of the full map. Two rules pick a cell's pixel; both take the valid pixel
nearest to the cell's centre, they differ in which pixels a cell may take:

* ``"surge"``: every source pixel belongs to exactly one cell, the one holding its centre
  (``floor((i + 0.5) h / H)``). Cells partition the map; no pixel is used twice.
* ``"moge"``: MoGe's rule (``mask_aware_nearest_resize`` of its evaluation and training code, the
  same as ``utils3d``'s ``masked_nearest_resize`` at the version MoGe pins). A cell of centre ``c``
  (in source pixels) searches a window of ``ceil(f)`` pixels per axis starting at ``round(c - f/2)``,
  ``f = max(1, H / h)``, with the centres, offsets and squared distances in float32 and ties going to
  the first pixel of the window in row-major order. At a non-integer ratio (NYUv2's 480 / 64 = 7.5)
  neighbouring windows overlap, so a pixel can stand for two cells while another is never seen;
  on a map smaller than the grid every cell takes the single pixel at ``round(c - 1/2)`` and pixels
  repeat. At integer ratios both rules pick the same pixels.

A cell whose candidates are all invalid is invalid. ``grid_sources`` returns each cell's pixel as a
flat index ``i * W + j`` so that callers can reuse one grid for several maps (the metrics' instance
rule needs to know which cells' pixels lie in an instance); ``masked_nearest_resize`` gathers maps.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["GRID_RULES", "check_grid_rule", "grid_sources", "masked_nearest_resize"]

GRID_RULES = ("moge", "surge")


def check_grid_rule(rule: str, name: str = "rule") -> str:
    if rule not in GRID_RULES:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, GRID_RULES))}, got {rule!r}")
    return rule


def _centre_cell_sources(mask: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """The "surge" rule on ``mask`` ``[B, H, W]``: sources and validity ``[B, h * w]``."""
    _, height, width = mask.shape
    target_h, target_w = size
    device = mask.device
    rows = torch.arange(height, device=device, dtype=torch.float64)
    cols = torch.arange(width, device=device, dtype=torch.float64)
    # Source pixel centre in target-cell units; each source pixel falls in exactly one cell.
    cell_y, cell_x = (rows + 0.5) * target_h / height, (cols + 0.5) * target_w / width
    ti, tj = cell_y.floor().long().clamp_max(target_h - 1), cell_x.floor().long().clamp_max(target_w - 1)
    distance = (cell_y - ti - 0.5)[:, None] ** 2 + (cell_x - tj - 0.5)[None, :] ** 2
    cell = (ti[:, None] * target_w + tj[None, :]).reshape(-1)
    # Rank pixels by distance (ties by index: a stable sort) so one integer min picks the nearest valid pixel.
    order = torch.sort(distance.reshape(-1), stable=True).indices
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=device)
    flat_mask = mask.reshape(-1, height * width)
    sentinel = height * width
    keys = torch.where(flat_mask, rank, sentinel)
    best = torch.full((flat_mask.shape[0], target_h * target_w), sentinel, dtype=torch.long, device=device)
    best = best.scatter_reduce(1, cell.expand_as(keys), keys, reduce="amin")
    valid = best < sentinel
    return order[best.clamp_max(sentinel - 1)], valid


def _window_axis(source: int, target: int, device) -> tuple[Tensor, Tensor, Tensor]:
    """One axis of the "moge" rule: candidate pixels ``[target, k]``, whether they exist, and their
    squared float32 distance to the cell centre."""
    footprint = max(1.0, source / target)
    # Float32 throughout, as the reference computes it: round() halves go to even, so the arithmetic
    # decides which window a cell gets at ratios like 7.5.
    centre = torch.linspace(0.5 / target, 1 - 0.5 / target, target, dtype=torch.float32, device=device) * source
    start = torch.round(centre - torch.tensor(footprint / 2, dtype=torch.float32, device=device)).long()
    candidates = start[:, None] + torch.arange(math.ceil(footprint), device=device)
    distance = torch.square(candidates.to(torch.float32) + 0.5 - centre[:, None])
    return candidates, (candidates >= 0) & (candidates < source), distance


def _window_sources(mask: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """The "moge" rule on ``mask`` ``[B, H, W]``: sources and validity ``[B, h * w]``."""
    batch, height, width = mask.shape
    target_h, target_w = size
    rows, rows_inside, dy = _window_axis(height, target_h, mask.device)
    cols, cols_inside, dx = _window_axis(width, target_w, mask.device)
    kh, kw = rows.shape[1], cols.shape[1]
    # Candidates of cell (a, b): rows[a] x cols[b], row-major within the window.
    flat = rows.clamp(0, height - 1)[:, None, :, None] * width + cols.clamp(0, width - 1)[None, :, None, :]
    inside = rows_inside[:, None, :, None] & cols_inside[None, :, None, :]
    distance = (dy[:, None, :, None] + dx[None, :, None, :]).reshape(target_h * target_w, kh * kw)
    flat, inside = flat.reshape(target_h * target_w, kh * kw), inside.reshape(target_h * target_w, kh * kw)
    candidate_valid = inside & mask.reshape(batch, height * width)[:, flat]
    nearest = torch.where(candidate_valid, distance, math.inf).argmin(-1, keepdim=True)  # first minimum
    source = flat.expand(batch, -1, -1).gather(-1, nearest)[..., 0]
    return source, candidate_valid.any(-1)


_RULES = {"surge": _centre_cell_sources, "moge": _window_sources}


def grid_sources(mask: Tensor, size: tuple[int, int], rule: str = "surge") -> tuple[Tensor, Tensor]:
    """For each cell of the ``size = (h, w)`` grid over ``mask`` ``[..., H, W]``: the flat index
    ``i * W + j`` of the pixel the rule picks and whether the cell is valid, both ``[..., h, w]``."""
    check_grid_rule(rule)
    *batch_shape, height, width = mask.shape
    target_h, target_w = size
    if target_h < 1 or target_w < 1:
        raise ValueError(f"size must be positive (h, w), got {tuple(size)}")
    source, valid = _RULES[rule](mask.reshape(-1, height, width).bool(), (target_h, target_w))
    return source.reshape(*batch_shape, target_h, target_w), valid.reshape(*batch_shape, target_h, target_w)


def masked_nearest_resize(
    *maps: Tensor, mask: Tensor, size: tuple[int, int], rule: str = "surge"
) -> tuple[tuple[Tensor, ...], Tensor]:
    """Resample ``maps`` (``[..., H, W, C]`` or ``[..., H, W]``) to ``size`` by taking, for each target
    cell, the valid source pixel the grid ``rule`` picks (module docstring).

    Returns the resampled maps and the target validity ``[..., h, w]`` (a cell with no valid pixel is
    invalid; its values are those of some pixel and must not be used).
    """
    *batch_shape, height, width = mask.shape
    source, valid = grid_sources(mask, size, rule)
    flat_source = source.reshape(-1, source.shape[-2] * source.shape[-1])
    outputs = []
    for m in maps:
        trailing = m.shape[len(batch_shape) + 2 :]
        flat = m.reshape(-1, height * width, *trailing)
        index = flat_source.reshape(flat_source.shape + (1,) * len(trailing)).expand(-1, -1, *trailing)
        outputs.append(flat.gather(1, index).reshape(*source.shape, *trailing))
    return tuple(outputs), valid
