"""Evaluation metrics of SurGe (paper section 4.1); lower is better unless the name says delta.

Per image (``pred``/``gt`` point maps ``[H, W, 3]`` in camera space, ``mask`` ``[H, W]``):

* ``abs_rel_glob``: MoGe's affine-invariant point AbsRel. The prediction is aligned by a scale and a
  3-D shift (ROE, weights 1/||P||, no truncation, solved on a 64 x 64 alignment grid of the valid
  pixels) and the error is ``mean ||P* - P|| / ||P||`` over valid pixels.
* ``abs_rel_loc``: the same per instance mask with its own alignment (weights 1/d_r), residuals
  divided by the instance's diameter ``d_r`` (the largest extent of its ground-truth bounding box),
  averaged over instances. Instances with fewer than 10 alignment-grid points are skipped.
* ``mae_normal``: paper eq. 4. Four cross-product normals around each pixel from its neighbours,
  averaged (``surge.geometry.point_map_normals``); the mean angle in degrees between predicted and
  ground-truth normals over pixels whose valid ground truth defines at least one local normal.
  Normals do not change under a positive scale and a shift, so no alignment is needed.
* ``depth_abs_rel`` / ``depth_delta1``: the z channel aligned by an affine (scale + shift) ROE fit
  with weights 1/z, then ``mean |z* - z| / z`` and the fraction with ``max(z*/z, z/z*) < 1.25``.
* ``points_delta1``: fraction of pixels with ``||P* - P|| < 0.25 min(||P||, ||P*||)`` (MoGe).

``protocol`` picks between two readings of these definitions (``PROTOCOLS``, docs/metrics.md):
``"moge"`` (the default) reproduces MoGe's evaluation code, which computed the published tables;
``"surge"`` is this project's own, which also corrects two defects of MoGe's code. They differ in:

* the alignment grid (``surge.geometry.grids``): MoGe's overlapping windows / cells that own the
  pixels whose centres they hold;
* AbsRel_loc's points: the cells of the one global grid whose pixel lies in the instance (MoGe) /
  a fresh grid over the instance alone; either way at least 10 of them;
* AbsRel denominators: ``|gt| + 1e-6`` (MoGe) / ``|gt|``;
* depth delta1: MoGe counts a prediction behind the camera (``z* < 0``, where both ratios are
  negative) as an inlier; ``"surge"`` counts it as an outlier (defect);
* the ROE anchor search: MoGe's leaves the cost of elements tied with the anchor out of the value it
  compares anchors by (``objective="moge"`` in ``surge.geometry.alignment``) and can so return a worse
  alignment; ``"surge"`` compares the exact objectives (defect).

Degenerate samples give the same result under both: no valid pixel gives nan for every metric (left
out of the means; MoGe's solvers raise ``IndexError``); a single valid point is aligned exactly onto
its label (AbsRel 0, delta1 1); an instance without 10 grid points or of zero diameter is skipped.

``MetricAccumulator`` averages per-image values per dataset and reports each dataset and the mean
over datasets.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from surge.geometry import point_map_normals
from surge.geometry.alignment import align_depth_affine, align_points_scale_xyz_shift
from surge.geometry.grids import grid_sources

__all__ = [
    "abs_rel_glob",
    "abs_rel_loc",
    "mae_normal",
    "depth_metrics",
    "evaluate_sample",
    "MetricAccumulator",
    "METRIC_NAMES",
    "Protocol",
    "PROTOCOLS",
    "DEFAULT_PROTOCOL",
    "get_protocol",
]

ALIGN_RESOLUTION = 64
MIN_INSTANCE_ALIGN_POINTS = 10

METRIC_NAMES = ("abs_rel_glob", "abs_rel_loc", "mae_normal", "depth_abs_rel", "depth_delta1", "points_delta1")


@dataclass(frozen=True)
class Protocol:
    """One reading of the metric definitions (module docstring)."""

    name: str
    grid: str  # alignment grid rule (surge.geometry.grids)
    instances_on_global_grid: bool  # AbsRel_loc aligns on the global grid's cells inside the instance
    relative_eps: float  # AbsRel divides by |gt| + relative_eps
    behind_camera_is_outlier: bool  # depth delta1
    objective: str  # how the ROE solver compares anchors (surge.geometry.alignment)


PROTOCOLS = {
    "moge": Protocol("moge", grid="moge", instances_on_global_grid=True, relative_eps=1e-6,
                     behind_camera_is_outlier=False, objective="moge"),
    "surge": Protocol("surge", grid="surge", instances_on_global_grid=False, relative_eps=0.0,
                      behind_camera_is_outlier=True, objective="exact"),
}
DEFAULT_PROTOCOL = "moge"


def get_protocol(protocol: str | Protocol) -> Protocol:
    """The ``Protocol`` named ``protocol`` (a ``Protocol`` passes through)."""
    if isinstance(protocol, Protocol):
        return protocol
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(map(repr, PROTOCOLS))}, got {protocol!r}")
    return PROTOCOLS[protocol]


def _check(pred: Tensor, gt: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    if pred.dim() != 3 or pred.shape[-1] != 3:
        raise ValueError(f"pred must be a point map [H, W, 3], got shape {tuple(pred.shape)}")
    if gt.shape != pred.shape:
        raise ValueError(f"gt must have pred's shape {tuple(pred.shape)}, got {tuple(gt.shape)}")
    if mask.shape != pred.shape[:2]:
        raise ValueError(f"mask must be [H, W] = {tuple(pred.shape[:2])}, got {tuple(mask.shape)}")
    mask = mask.bool() & torch.isfinite(gt).all(-1)
    if not bool(torch.isfinite(pred[mask]).all()):
        raise ValueError("pred has non-finite points inside the valid mask")
    return pred.double(), torch.where(mask[..., None], gt, 1.0).double(), mask


def _check_instances(instances: Tensor, mask: Tensor) -> None:
    if instances.shape != mask.shape:
        raise ValueError(f"instances must be [H, W] = {tuple(mask.shape)}, got {tuple(instances.shape)}")


def _grid_cells(mask: Tensor, resolution: int, protocol: Protocol) -> Tensor:
    """Flat pixel indices of the valid cells of the alignment grid over ``mask`` (MoGe's may repeat a pixel)."""
    source, valid = grid_sources(mask, (resolution, resolution), protocol.grid)
    return source[valid]


def _aligned_points(pred: Tensor, gt: Tensor, cells: Tensor, weight: Callable[[Tensor], Tensor], protocol: Protocol,
                    apply_to: Tensor) -> Tensor:
    """``apply_to`` after the scale + xyz-shift ROE alignment of ``pred`` onto ``gt`` on ``cells``."""
    pred_lr, gt_lr = pred.reshape(-1, 3)[cells], gt.reshape(-1, 3)[cells]
    scale, shift = align_points_scale_xyz_shift(pred_lr, gt_lr, weight(gt_lr), objective=protocol.objective)
    return scale * apply_to + shift


def _inverse_norm(points: Tensor) -> Tensor:
    return 1 / points.norm(dim=-1).clamp_min(1e-12)


def _global_abs_rel(pred: Tensor, gt: Tensor, mask: Tensor, cells: Tensor, protocol: Protocol) -> tuple[float, Tensor]:
    aligned = _aligned_points(pred, gt, cells, _inverse_norm, protocol, pred)
    error = (aligned - gt).norm(dim=-1) / (gt.norm(dim=-1) + protocol.relative_eps)
    return float(error[mask].mean()), aligned


def abs_rel_glob(
    pred: Tensor, gt: Tensor, mask: Tensor, align_resolution: int = ALIGN_RESOLUTION, protocol: str = DEFAULT_PROTOCOL
) -> float:
    """Global point AbsRel after scale + 3-D shift alignment (nan when nothing is valid).

    ``align_resolution``: side of the grid the alignment is solved on (MoGe: 64).
    """
    protocol = get_protocol(protocol)
    pred, gt, mask = _check(pred, gt, mask)
    if not bool(mask.any()):
        return math.nan
    return _global_abs_rel(pred, gt, mask, _grid_cells(mask, align_resolution, protocol), protocol)[0]


def _points_delta1(aligned: Tensor, gt: Tensor, mask: Tensor) -> float:
    a, g = aligned[mask], gt[mask]
    err = (a - g).norm(dim=-1)
    return float((err < 0.25 * torch.minimum(a.norm(dim=-1), g.norm(dim=-1))).double().mean())


def _instance_cells(region: Tensor, instance_of_cell: Tensor, global_cells: Tensor, instance_id: int,
                    resolution: int, protocol: Protocol) -> Tensor:
    if protocol.instances_on_global_grid:
        return global_cells[instance_of_cell == instance_id]
    return _grid_cells(region, resolution, protocol)


def _local_abs_rel(pred: Tensor, gt: Tensor, mask: Tensor, instances: Tensor, global_cells: Tensor,
                   resolution: int, protocol: Protocol) -> float:
    instance_of_cell = instances.reshape(-1)[global_cells]
    errors = []
    for instance_id in torch.unique(instances[mask]).tolist():
        if instance_id == 0:
            continue
        region = mask & (instances == instance_id)
        cells = _instance_cells(region, instance_of_cell, global_cells, instance_id, resolution, protocol)
        if cells.numel() < MIN_INSTANCE_ALIGN_POINTS:
            continue
        gt_region = gt[region]
        diameter = float((gt_region.max(0).values - gt_region.min(0).values).max())
        if not diameter > 0:
            continue
        aligned = _aligned_points(pred, gt, cells, lambda g: torch.full(g.shape[:1], 1 / diameter, dtype=g.dtype),
                                  protocol, pred[region])
        errors.append(float(((aligned - gt_region).norm(dim=-1) / diameter).mean()))
    return sum(errors) / len(errors) if errors else math.nan


def abs_rel_loc(
    pred: Tensor, gt: Tensor, mask: Tensor, instances: Tensor, align_resolution: int = ALIGN_RESOLUTION,
    protocol: str = DEFAULT_PROTOCOL,
) -> float:
    """Instance-wise local point AbsRel. ``instances`` ``[H, W]`` int: 0 is no instance, every other
    id is one region. nan when no instance qualifies."""
    protocol = get_protocol(protocol)
    pred, gt, mask = _check(pred, gt, mask)
    _check_instances(instances, mask)
    global_cells = _grid_cells(mask, align_resolution, protocol)
    return _local_abs_rel(pred, gt, mask, instances, global_cells, align_resolution, protocol)


def mae_normal(pred: Tensor, gt: Tensor, mask: Tensor) -> float:
    """Mean angle (degrees) between point-map normals of prediction and ground truth (paper eq. 4)."""
    pred, gt, mask = _check(pred, gt, mask)
    gt_normals, normal_mask = point_map_normals(gt, mask)
    pred_normals, _ = point_map_normals(pred, mask)
    if not bool(normal_mask.any()):
        return math.nan
    cos = (pred_normals * gt_normals).sum(-1)
    sin = torch.linalg.cross(pred_normals, gt_normals, dim=-1).norm(dim=-1)
    return float(torch.rad2deg(torch.atan2(sin, cos))[normal_mask].mean())


def depth_metrics(
    pred_depth: Tensor, gt_depth: Tensor, mask: Tensor, align_resolution: int = ALIGN_RESOLUTION,
    protocol: str = DEFAULT_PROTOCOL,
) -> dict[str, float]:
    """Affine-aligned depth AbsRel and delta1 (MoGe's ``depth_affine_invariant``)."""
    protocol = get_protocol(protocol)
    mask = mask.bool() & torch.isfinite(gt_depth) & (gt_depth > 0)
    if not bool(mask.any()):
        return {"depth_abs_rel": math.nan, "depth_delta1": math.nan}
    pred_depth, gt_depth = pred_depth.double(), torch.where(mask, gt_depth, 1.0).double()
    cells = _grid_cells(mask, align_resolution, protocol)
    p, g = pred_depth.reshape(-1)[cells], gt_depth.reshape(-1)[cells]
    scale, shift = align_depth_affine(p, g, 1 / g, objective=protocol.objective)
    aligned = (scale * pred_depth + shift)[mask]
    target = gt_depth[mask]
    inlier = torch.maximum(aligned / target, target / aligned) < 1.25
    if protocol.behind_camera_is_outlier:
        inlier &= aligned > 0
    return {
        "depth_abs_rel": float(((aligned - target).abs() / (target + protocol.relative_eps)).mean()),
        "depth_delta1": float(inlier.double().mean()),
    }


def evaluate_sample(
    pred: Tensor, gt: Tensor, mask: Tensor, instances: Tensor | None = None, align_resolution: int = ALIGN_RESOLUTION,
    protocol: str = DEFAULT_PROTOCOL,
) -> dict[str, float]:
    """All metrics for one image under ``protocol``; ``abs_rel_loc`` only when ``instances`` is given.
    The global alignment grid is built once and shared, as MoGe's evaluation does."""
    protocol = get_protocol(protocol)
    pred_d, gt_d, valid = _check(pred, gt, mask)
    if not bool(valid.any()):
        return {name: math.nan for name in METRIC_NAMES}
    cells = _grid_cells(valid, align_resolution, protocol)
    abs_rel, aligned = _global_abs_rel(pred_d, gt_d, valid, cells, protocol)
    result = {
        "abs_rel_glob": abs_rel,
        "points_delta1": _points_delta1(aligned, gt_d, valid),
        "mae_normal": mae_normal(pred, gt, mask),
        **depth_metrics(pred[..., 2], gt[..., 2], valid, align_resolution, protocol),
    }
    if instances is not None:
        _check_instances(instances, valid)
        result["abs_rel_loc"] = _local_abs_rel(pred_d, gt_d, valid, instances, cells, align_resolution, protocol)
    return result


class MetricAccumulator:
    """Per-dataset means of per-image metrics (nan values, e.g. an image without instances, are left out)."""

    def __init__(self):
        self._sums: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self._counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))

    def add(self, dataset: str, metrics: dict[str, float]) -> None:
        for name, value in metrics.items():
            if value is not None and not math.isnan(value):
                self._sums[dataset][name] += value
                self._counts[dataset][name] += 1

    def report(self) -> dict[str, dict[str, float]]:
        """``{dataset: {metric: mean}}`` plus ``"mean"``: the unweighted mean over datasets per metric."""
        report = {
            dataset: {name: self._sums[dataset][name] / count for name, count in counts.items()}
            for dataset, counts in self._counts.items()
        }
        names = sorted({name for metrics in report.values() for name in metrics})
        if report:
            report["mean"] = {
                name: sum(m[name] for m in report.values() if name in m) / sum(name in m for m in report.values())
                for name in names
            }
        return report

    @staticmethod
    def format(report: dict[str, dict[str, float]]) -> str:
        """A plain-text table: AbsRel values in percent, angles in degrees, deltas in percent."""
        names = [n for n in METRIC_NAMES if any(n in m for m in report.values())]
        header = f"{'dataset':<16}" + "".join(f"{n:>15}" for n in names)
        lines = [header, "-" * len(header)]
        for dataset, metrics in report.items():
            cells = []
            for n in names:
                v = metrics.get(n, math.nan)
                cells.append(f"{v:>15.2f}" if n == "mae_normal" else f"{100 * v:>15.2f}")
            lines.append(f"{dataset:<16}" + "".join(cells))
        return "\n".join(lines)
