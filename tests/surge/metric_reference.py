"""Loop-based re-statements of the two metric protocols (docs/metrics.md), for the tests.

Written from the definitions, slow and plain, on small maps: MoGe's evaluation ("moge": overlapping
alignment windows, the global grid's cells for instances, ``|gt| + 1e-6`` denominators, behind-camera
depths as delta1 inliers, anchors compared without the elements tied with the anchor) and this
project's ("surge"). Nothing here calls the code under test.
"""

from __future__ import annotations

import math

import numpy as np

MOGE_EPS = 1e-6


def moge_cells(mask: np.ndarray, h: int, w: int) -> list:
    """MoGe's alignment grid: for each cell (row-major) the (i, j) of its pixel or None.

    A cell of centre c searches ceil(f) pixels per axis from round(c - f/2), f = max(1, H/h); the
    valid pixel of least squared distance from its centre to c wins, the first in row-major order on
    ties. (Grid sides here are powers of two, so the centres are exact and float32 changes nothing;
    Python's round() sends halves to even, as torch.round does.)
    """
    height, width = mask.shape
    fh, fw = max(1.0, height / h), max(1.0, width / w)
    cells = []
    for a in range(h):
        for b in range(w):
            cy, cx = (a + 0.5) / h * height, (b + 0.5) / w * width
            top, left = round(cy - fh / 2), round(cx - fw / 2)
            best, best_d = None, math.inf
            for i in range(top, top + math.ceil(fh)):
                for j in range(left, left + math.ceil(fw)):
                    if 0 <= i < height and 0 <= j < width and mask[i, j]:
                        d = (i + 0.5 - cy) ** 2 + (j + 0.5 - cx) ** 2
                        if d < best_d:
                            best, best_d = (i, j), d
            cells.append(best)
    return cells


def surge_cells(mask: np.ndarray, h: int, w: int) -> list:
    """This project's grid: a cell takes, among the valid pixels whose centres it holds, the one
    nearest its centre (the first in row-major order on ties)."""
    height, width = mask.shape
    best = {}
    for i in range(height):
        for j in range(width):
            cy, cx = (i + 0.5) * h / height, (j + 0.5) * w / width
            a, b = min(int(cy), h - 1), min(int(cx), w - 1)
            d = (cy - a - 0.5) ** 2 + (cx - b - 0.5) ** 2
            if mask[i, j] and ((a, b) not in best or d < best[a, b][0] - 1e-12):
                best[a, b] = (d, (i, j))
    return [best[a, b][1] if (a, b) in best else None for a in range(h) for b in range(w)]


CELLS = {"moge": moge_cells, "surge": surge_cells}


def roe_align(src: np.ndarray, tgt: np.ndarray, weight: np.ndarray, protocol: str) -> tuple[float, np.ndarray]:
    """Scale and shift (all axes of ``src`` ``[n, C]``) minimising sum w |s src + t - tgt| over shifts
    that put one point on its label: every anchor k, every root of the anchored 1-D problem.

    "moge" compares by the objective without the elements whose anchored src is 0 and keeps the last
    of equal anchors; "surge" counts every element and keeps the first. No root at all (every point
    on the anchor): scale 0, valued by the full objective at scale 0 under both.
    """
    n, channels = src.shape
    best = None
    for k in range(n):
        x, y = (src - src[k]).ravel(), (tgt - tgt[k]).ravel()
        w = np.repeat(weight, channels)
        counted = x != 0 if protocol == "moge" else np.ones_like(x, dtype=bool)
        roots = [y[e] / x[e] for e in range(x.size) if x[e] != 0]
        if roots:
            values = [float((w * np.abs(a * x - y))[counted].sum()) for a in roots]
            value = min(values)
            scale = min(a for a, v in zip(roots, values) if v == value)
        else:
            value, scale = float((w * np.abs(y)).sum()), 0.0
        if best is None or value < best[0] or (protocol == "moge" and value == best[0]):
            best = (value, scale, k)
    _, scale, k = best
    return scale, tgt[k] - scale * src[k]


def _grid_points(mask, resolution, protocol):
    return [c for c in CELLS[protocol](mask, resolution, resolution) if c is not None]


def abs_rel_glob(pred, gt, mask, resolution, protocol):
    cells = _grid_points(mask, resolution, protocol)
    src, tgt = np.array([pred[c] for c in cells]), np.array([gt[c] for c in cells])
    scale, shift = roe_align(src, tgt, 1 / np.linalg.norm(tgt, axis=-1), protocol)
    eps = MOGE_EPS if protocol == "moge" else 0.0
    errors = [np.linalg.norm(scale * pred[i, j] + shift - gt[i, j]) / (np.linalg.norm(gt[i, j]) + eps)
              for i, j in zip(*np.nonzero(mask))]
    return float(np.mean(errors))


def abs_rel_loc(pred, gt, mask, instances, resolution, protocol, min_cells=10):
    """Mean over instances of mean ||P* - P|| / d_r; None when no instance counts."""
    global_cells = _grid_points(mask, resolution, protocol)
    errors = []
    for instance in sorted(set(instances[mask].tolist()) - {0}):
        region = mask & (instances == instance)
        if protocol == "moge":
            cells = [c for c in global_cells if instances[c] == instance]
        else:
            cells = _grid_points(region, resolution, protocol)
        if len(cells) < min_cells:
            continue
        labels = gt[region]
        diameter = float((labels.max(0) - labels.min(0)).max())
        src, tgt = np.array([pred[c] for c in cells]), np.array([gt[c] for c in cells])
        scale, shift = roe_align(src, tgt, np.full(len(cells), 1 / diameter), protocol)
        errors.append(float(np.mean(np.linalg.norm(scale * pred[region] + shift - labels, axis=-1) / diameter)))
    return float(np.mean(errors)) if errors else None


def aligned_depth(pred, gt, mask, resolution, protocol):
    """The valid pixels' depths after the affine ROE alignment (weights 1/z)."""
    cells = _grid_points(mask, resolution, protocol)
    src, tgt = np.array([[pred[c]] for c in cells]), np.array([[gt[c]] for c in cells])
    scale, shift = roe_align(src, tgt, 1 / tgt[:, 0], protocol)
    return scale * pred[mask] + shift[0]


def depth_metrics(pred, gt, mask, resolution, protocol):
    """(AbsRel, delta1) of the affine-aligned depth."""
    aligned, target = aligned_depth(pred, gt, mask, resolution, protocol), gt[mask]
    eps = MOGE_EPS if protocol == "moge" else 0.0
    rel = float(np.mean(np.abs(aligned - target) / (target + eps)))
    with np.errstate(divide="ignore"):
        inlier = np.maximum(aligned / target, target / aligned) < 1.25
    if protocol == "surge":
        inlier &= aligned > 0
    return rel, float(np.mean(inlier))
