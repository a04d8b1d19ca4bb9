"""Training losses of SurGe (paper section 3.2): MoGe's affine-invariant point losses plus L_pgm.

Every term takes a predicted and a ground-truth point map ``[B, H, W, 3]`` (camera space) and the
validity ``[B, H, W]`` and returns one value per sample ``[B]``, so that a batch's loss is a plain sum
over samples (what keeps gradient accumulation and data-parallel training equal to one big batch).
Ground-truth points that are not finite are treated as invalid whatever the mask says.

* ``global_point_loss`` (L_glob): ROE alignment of the prediction (scale + z shift, weights 1/z,
  truncation 1, on a nearest-resampled grid), then the 1/z-weighted L1 to the labels.
* ``local_point_loss`` (L_loc,level): patches that are 3-D balls of diameter 1/level of the image
  diagonal (in pixels, projected at the anchor's depth), anchors importance-sampled towards fine
  structures; each patch gets its own scale + xyz-shift ROE alignment before the weighted L1.
* ``point_gradient_loss`` (L_pgm): ``surge_ops.pgm_loss`` with the ground truth's occlusion edges.
* ``normal_loss`` (L_normal, MoGe) and ``gradient_matching_loss`` (L_gm, log-depth gradient
  matching on z) for the surface-loss ablations.

``protocol`` (``"moge"``, the default, or ``"surge"``) picks the rule of the alignment grids of L_glob
and L_loc (``surge.geometry.grids``): MoGe's overlapping windows, which MoGe's training code uses and
so, as far as can be known, the paper's training did; or cells that own the pixels whose centres
they hold. It also picks how many valid points an L_loc patch needs: MoGe's 32 under ``"moge"``;
``min(32, half the patch window)`` under ``"surge"``, so that small training images keep their finest
level (the two agree from windows of 9 x 9 pixels up; at level 16 on a 64 x 64 map the windows are
7 x 7 and balls hold about 25 pixels, which MoGe drops). The solvers are the same under both.

``LossSet`` weighs these per label type (synthetic / sfm / lidar) as the paper's training recipe.
One difference to MoGe under both protocols, at the edges: local patches are drawn per sample from a
per-sample random generator (MoGe draws the batch's patches from one pool), so a sample's loss does
not depend on the batch it is in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

import surge_ops
from surge import validation as check
from surge.geometry.alignment import align_points_scale_xyz_shift, align_points_scale_z_shift
from surge.geometry.grids import check_grid_rule, masked_nearest_resize

__all__ = [
    "global_point_loss",
    "local_point_loss",
    "point_gradient_loss",
    "normal_loss",
    "gradient_matching_loss",
    "focal_from_intrinsics",
    "LossTerm",
    "LossSet",
    "DEFAULT_TERMS",
    "DEFAULT_LABEL_WEIGHTS",
    "DEFAULT_LOSS_PROTOCOL",
]

# What MoGe's training code (and so, as far as can be known, the paper's training) aligns on.
DEFAULT_LOSS_PROTOCOL = "moge"


def _sanitize(gt: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    mask = mask.bool() & torch.isfinite(gt).all(-1)
    return torch.where(mask[..., None], gt, torch.ones_like(gt)), mask


def _check_maps(pred: Tensor, gt: Tensor, mask: Tensor) -> None:
    if pred.dim() != 4 or pred.shape[-1] != 3:
        raise ValueError(f"pred must be a point map [B, H, W, 3], got shape {tuple(pred.shape)}")
    if gt.shape != pred.shape:
        raise ValueError(f"gt must have pred's shape {tuple(pred.shape)}, got {tuple(gt.shape)}")
    if mask.shape != pred.shape[:3]:
        raise ValueError(f"mask must be [B, H, W] = {tuple(pred.shape[:3])}, got {tuple(mask.shape)}")


def focal_from_intrinsics(intrinsics: Tensor) -> Tensor:
    """Focal length relative to the image diagonal, from normalised intrinsics ``[..., 3, 3]``."""
    return 1 / (intrinsics[..., 0, 0] ** -2 + intrinsics[..., 1, 1] ** -2).sqrt()


def global_point_loss(
    pred: Tensor, gt: Tensor, mask: Tensor, *, align_resolution: int = 32, trunc: float = 1.0,
    protocol: str = DEFAULT_LOSS_PROTOCOL,
) -> tuple[Tensor, Tensor]:
    """L_glob per sample ``[B]`` and the alignment scale ``[B]`` (detached; 0 where alignment failed:
    a sample without a valid pixel, or whose alignment gives no positive scale, costs 0 with zero
    gradient)."""
    _check_maps(pred, gt, mask)
    gt, mask = _sanitize(gt, mask)
    size = (align_resolution, align_resolution)
    (pred_lr, gt_lr), lr_mask = masked_nearest_resize(pred, gt, mask=mask, size=size, rule=check_grid_rule(protocol, "protocol"))
    weight_lr = lr_mask / gt_lr[..., 2].clamp_min(1e-2)
    scale, shift = align_points_scale_z_shift(
        pred_lr.flatten(1, 2), gt_lr.flatten(1, 2), weight_lr.flatten(1).to(pred.dtype), trunc=trunc
    )
    ok = scale > 0
    scale, shift = torch.where(ok, scale, 0.0), torch.where(ok[:, None], shift, 0.0)
    aligned = scale[:, None, None, None] * pred + shift[:, None, None, :]
    weight = (ok[:, None, None] & mask) / gt[..., 2].clamp_min(1e-5)
    # Keeps a few near-zero depths from dominating (MoGe's guard).
    mean_weight = (weight * mask).sum((1, 2)) / mask.sum((1, 2)).clamp_min(1)
    weight = torch.minimum(weight, 10 * mean_weight[:, None, None])
    loss = ((aligned - gt).abs() * weight[..., None]).mean((1, 2, 3))
    return loss, scale.detach()


def _squared_distance(a: Tensor, b: Tensor) -> Tensor:
    # Summing the three squares directly is far faster on the CPU than a norm over a size-3 axis.
    d = a - b
    return d[..., 0].square() + d[..., 1].square() + d[..., 2].square()


def _anchor_sampling_weights(gt: Tensor, mask: Tensor, radius_2d: int, radius_3d: Tensor, generator, num_test=64):
    """Probability of each pixel as a patch anchor: inversely proportional to how many of
    ``num_test`` random pixels within ``radius_2d`` fall in its 3-D ball, which favours thin parts."""
    height, width = mask.shape
    device = gt.device
    di = torch.randint(-radius_2d, radius_2d + 1, (height, width, num_test), generator=generator, device=device)
    dj = torch.randint(-radius_2d, radius_2d + 1, (height, width, num_test), generator=generator, device=device)
    ii = torch.arange(height, device=device)[:, None, None] + di
    jj = torch.arange(width, device=device)[None, :, None] + dj
    inside = (ii >= 0) & (ii < height) & (jj >= 0) & (jj < width)
    flat = (ii.clamp(0, height - 1) * width + jj.clamp(0, width - 1)).reshape(-1)
    tests = gt.reshape(-1, 3).index_select(0, flat).reshape(height, width, num_test, 3)
    near = _squared_distance(tests, gt[:, :, None]) <= radius_3d[:, :, None].square()
    count = (near & inside & mask.reshape(-1)[flat].reshape(height, width, num_test)).sum(-1).clamp_min(1)
    weight = torch.where(mask, 1.0 / count, 0.0)
    return weight / weight.sum().clamp_min(1e-12)


def local_point_loss(
    pred: Tensor,
    gt: Tensor,
    mask: Tensor,
    focal: Tensor,
    global_scale: Tensor | None,
    *,
    level: int,
    align_resolution: int,
    num_patches: int,
    trunc: float = 1.0,
    generators: list[torch.Generator] | None = None,
    protocol: str = DEFAULT_LOSS_PROTOCOL,
) -> Tensor:
    """L_loc,level per sample ``[B]``. ``focal`` ``[B]`` is relative to the image diagonal; ``global_scale``
    ``[B]`` (from L_glob) rejects patches whose own scale differs from it by more than 10x. A sample
    without a valid pixel or without any kept patch costs 0 with zero gradient."""
    _check_maps(pred, gt, mask)
    gt, mask = _sanitize(gt, mask)
    grid = _PatchGrid(align_resolution, check_grid_rule(protocol, "protocol"))
    losses = []
    for b in range(pred.shape[0]):
        generator = generators[b] if generators is not None else None
        scale_b = global_scale[b] if global_scale is not None else None
        losses.append(_local_loss_one(pred[b], gt[b], mask[b], focal[b], scale_b, level, grid, num_patches, trunc, generator))
    return torch.stack(losses)


MOGE_PATCH_POINTS = 32  # the valid points MoGe's affine_invariant_local_loss needs in a patch


@dataclass(frozen=True)
class _PatchGrid:
    """The alignment grid of the local patches: its side and rule (the protocol's name)."""

    resolution: int
    rule: str

    def min_points(self, window: int) -> int:
        """The valid points a patch of ``window`` pixels needs to be kept (module docstring)."""
        if self.rule == "moge":
            return MOGE_PATCH_POINTS
        return min(MOGE_PATCH_POINTS, math.ceil(window / 2))


def _local_loss_one(pred, gt, mask, focal, global_scale, level, grid: _PatchGrid, num_patches, trunc, generator):
    height, width = mask.shape
    zero = pred.sum() * 0
    if not bool(mask.any()):
        return zero
    radius_2d = math.ceil(0.5 / level * math.hypot(height, width))
    radius_3d = 0.5 / level / focal * gt[..., 2]
    sampling = _anchor_sampling_weights(gt, mask, radius_2d, radius_3d, generator)
    valid_i, valid_j = torch.nonzero(mask, as_tuple=True)
    pick = torch.multinomial(sampling[valid_i, valid_j], num_patches, replacement=True, generator=generator)
    anchor_i, anchor_j = valid_i[pick], valid_j[pick]

    offsets = torch.arange(-radius_2d, radius_2d + 1, device=pred.device)
    patch_i = anchor_i[:, None, None] + offsets[None, :, None]
    patch_j = anchor_j[:, None, None] + offsets[None, None, :]
    inside = (patch_i >= 0) & (patch_i < height) & (patch_j >= 0) & (patch_j < width)
    patch_i, patch_j = patch_i.clamp(0, height - 1), patch_j.clamp(0, width - 1)
    anchor_points = gt[anchor_i, anchor_j]
    patch_radius = 0.5 / level / focal * anchor_points[:, 2]
    gt_patch = gt[patch_i, patch_j]
    patch_mask = inside & mask[patch_i, patch_j]
    patch_mask &= _squared_distance(gt_patch, anchor_points[:, None, None]) <= patch_radius[:, None, None].square()

    window = (2 * radius_2d + 1) ** 2
    keep = patch_mask.sum((1, 2)) >= grid.min_points(window)
    if not bool(keep.any()):
        return zero
    patch_i, patch_j, patch_mask = patch_i[keep], patch_j[keep], patch_mask[keep]
    gt_patch, patch_radius = gt_patch[keep], patch_radius[keep]
    pred_patch = pred[patch_i, patch_j]

    size = (grid.resolution, grid.resolution)
    (pred_lr, gt_lr), lr_mask = masked_nearest_resize(pred_patch, gt_patch, mask=patch_mask, size=size, rule=grid.rule)
    weight_lr = (lr_mask / (patch_radius[:, None, None] + 1e-7)).flatten(1).to(pred.dtype)
    scale, shift = align_points_scale_xyz_shift(pred_lr.flatten(1, 2), gt_lr.flatten(1, 2), weight_lr, trunc=trunc)
    if global_scale is not None:
        ratio = scale / global_scale
        ok = (ratio > 0.1) & (ratio < 10.0) & (global_scale > 0)
    else:
        ok = scale > 0
    scale, shift = torch.where(ok, scale, 0.0), torch.where(ok[:, None], shift, 0.0)
    patch_mask = patch_mask & ok[:, None, None]
    aligned = scale[:, None, None, None] * pred_patch + shift[:, None, None, :]

    depth = gt[..., 2][mask]
    harmonic_mean = depth.numel() / (1 / depth).sum()
    weight = patch_mask / gt_patch[..., 2].clamp_min(0.1 * harmonic_mean)
    per_patch = ((aligned - gt_patch).abs() * weight[..., None]).mean((1, 2, 3))
    return per_patch.sum() / num_patches


def point_gradient_loss(pred: Tensor, gt: Tensor, mask: Tensor, *, edge_threshold: float | None = None) -> Tensor:
    """L_pgm per sample ``[B]``, skipping pairs on the ground truth's occlusion edges."""
    _check_maps(pred, gt, mask)
    gt, mask = _sanitize(gt, mask)
    gt = gt.detach().to(pred.dtype)
    edges = surge_ops.occlusion_edges(gt, mask) if edge_threshold is None else surge_ops.occlusion_edges(gt, mask, edge_threshold)
    return surge_ops.pgm_loss(pred, gt, mask, edges, reduction="none")


def _angle_between(a: Tensor, b: Tensor) -> Tensor:
    return torch.atan2(torch.linalg.cross(a, b, dim=-1).norm(dim=-1) + 1e-12, (a * b).sum(-1))


def _smooth_l1_angle(angle: Tensor, beta: float) -> Tensor:
    return torch.where(angle < beta, 0.5 * angle.square() / beta, angle - 0.5 * beta)


def normal_loss(pred: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    """L_normal (MoGe) per sample ``[B]``: angles between the four corner normals of every 2 x 2 quad,
    clamped to [1, 90] degrees, smooth below 3 degrees."""
    _check_maps(pred, gt, mask)
    gt, mask = _sanitize(gt, mask)

    def corners(t):
        return t[:, :-1, :-1], t[:, :-1, 1:], t[:, 1:, :-1], t[:, 1:, 1:]

    def corner_normals(p):
        lu, ru, ld, rd = corners(p)
        return (
            torch.linalg.cross(ru - rd, ld - rd, dim=-1),
            torch.linalg.cross(lu - ru, rd - ru, dim=-1),
            torch.linalg.cross(ld - lu, ru - lu, dim=-1),
            torch.linalg.cross(rd - ld, lu - ld, dim=-1),
        )

    m_lu, m_ru, m_ld, m_rd = corners(mask)
    masks = (m_ru & m_ld & m_rd, m_lu & m_rd & m_ru, m_ld & m_ru & m_lu, m_rd & m_lu & m_ld)
    low, high, beta = math.radians(1), math.radians(90), math.radians(3)
    total = 0
    for n_pred, n_gt, m in zip(corner_normals(pred), corner_normals(gt), masks):
        total = total + m * _smooth_l1_angle(_angle_between(n_pred, n_gt).clamp(low, high), beta)
    return total.mean((1, 2)) / (4 * max(pred.shape[1:3]))


def _pair_mean(values: Tensor, valid: Tensor) -> Tensor:
    return (values * valid).sum((1, 2)) / valid.sum((1, 2)).clamp_min(1)


def gradient_matching_loss(pred: Tensor, gt: Tensor, mask: Tensor, eps: float = 1e-6) -> Tensor:
    """L_gm per sample ``[B]``: log-depth gradient matching on z (paper eq. 1)."""
    _check_maps(pred, gt, mask)
    gt, mask = _sanitize(gt, mask)
    log_pred, log_gt = pred[..., 2].clamp_min(eps).log(), gt[..., 2].clamp_min(eps).log()
    dx = ((log_pred[:, :, 1:] - log_pred[:, :, :-1]) - (log_gt[:, :, 1:] - log_gt[:, :, :-1])).abs()
    dy = ((log_pred[:, 1:] - log_pred[:, :-1]) - (log_gt[:, 1:] - log_gt[:, :-1])).abs()
    valid_x, valid_y = mask[:, :, 1:] & mask[:, :, :-1], mask[:, 1:] & mask[:, :-1]
    return 0.5 * _pair_mean(dx, valid_x) + 0.5 * _pair_mean(dy, valid_y)


_KINDS = ("glob", "loc", "pgm", "normal", "gm")


@dataclass
class LossTerm:
    """One loss term's kind and parameters. ``kind``: glob, loc, pgm, normal or gm."""

    kind: str
    level: int = 4
    align_resolution: int = 16
    num_patches: int = 16
    trunc: float = 1.0

    def __post_init__(self):
        check.choice("kind", self.kind, _KINDS)
        for name in ("level", "align_resolution", "num_patches"):
            check.integer_at_least(name, getattr(self, name), 1)
        check.positive("trunc", self.trunc)


# MoGe's v1 training parameters for the terms (alignment grids and patch counts per level).
DEFAULT_TERMS: dict[str, LossTerm] = {
    "glob": LossTerm("glob", align_resolution=32),
    "loc4": LossTerm("loc", level=4, align_resolution=16, num_patches=16),
    "loc16": LossTerm("loc", level=16, align_resolution=8, num_patches=256),
    "loc64": LossTerm("loc", level=64, align_resolution=4, num_patches=4096),
    "pgm": LossTerm("pgm"),
    "normal": LossTerm("normal"),
    "gm": LossTerm("gm"),
}

# The paper's objective per label quality (appendix C).
DEFAULT_LABEL_WEIGHTS: dict[str, dict[str, float]] = {
    "synthetic": {"glob": 1.0, "loc4": 1.0, "loc16": 1.0, "loc64": 1.0, "pgm": 10.0},
    "sfm": {"glob": 1.0, "loc4": 1.0, "loc16": 1.0},
    "lidar": {"glob": 1.0, "loc4": 1.0},
}

@dataclass
class LossSet:
    """Weighted loss terms per label type. ``__call__`` returns the per-sample total ``[B]`` and the
    per-term per-sample values (detached) for logging."""

    label_weights: dict[str, dict[str, float]] = field(default_factory=lambda: {k: dict(v) for k, v in DEFAULT_LABEL_WEIGHTS.items()})
    terms: dict[str, LossTerm] = field(default_factory=lambda: dict(DEFAULT_TERMS))
    protocol: str = DEFAULT_LOSS_PROTOCOL  # alignment grid rule of L_glob and L_loc (module docstring)

    def __post_init__(self):
        check_grid_rule(self.protocol, "protocol")
        for name, term in self.terms.items():
            if not isinstance(term, LossTerm):
                raise check.InvalidType(f"terms[{name!r}]", "must be a LossTerm", term)
        for label, weights in self.label_weights.items():
            for name in weights:
                if name not in self.terms:
                    raise ValueError(f"label type {label!r} weighs unknown loss term {name!r}; known: {sorted(self.terms)}")

    def __call__(
        self,
        pred: Tensor,
        gt: Tensor,
        mask: Tensor,
        intrinsics: Tensor,
        label_types: list[str],
        generators: list[torch.Generator] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        for label in label_types:
            if label not in self.label_weights:
                raise ValueError(f"unknown label type {label!r}; loss weights exist for {sorted(self.label_weights)}")
        # Losses run in fp32 at least, whatever precision produced the prediction.
        dtype = torch.promote_types(pred.dtype, torch.float32)
        pred, gt = pred.to(dtype), gt.to(dtype)
        weights = {
            name: torch.tensor([self.label_weights[label].get(name, 0.0) for label in label_types], device=pred.device)
            for name in self.terms
        }
        active = [name for name, w in weights.items() if bool((w > 0).any())]
        total = pred.new_zeros(pred.shape[0])
        values: dict[str, Tensor] = {}
        weights = {name: w.to(dtype) for name, w in weights.items()}
        # L_glob runs first whenever a local term runs: its scale vets the local patches' scales.
        glob = next((n for n, t in self.terms.items() if t.kind == "glob"), None)
        global_scale = None
        if glob is not None and (glob in active or any(self.terms[n].kind == "loc" for n in active)):
            term = self.terms[glob]
            value, global_scale = global_point_loss(pred, gt, mask, align_resolution=term.align_resolution, trunc=term.trunc,
                                                    protocol=self.protocol)
            if glob in active:
                values[glob], total = value.detach(), total + weights[glob] * value
        context = {"focal": focal_from_intrinsics(intrinsics.float()), "global_scale": global_scale, "generators": generators,
                   "protocol": self.protocol}
        for name in active:
            term = self.terms[name]
            if term.kind == "glob":
                continue
            value = _TERM_FUNCTIONS[term.kind](term, pred, gt, mask, context)
            values[name], total = value.detach(), total + weights[name] * value
        return total, values


def _local_term(term: LossTerm, pred, gt, mask, context) -> Tensor:
    return local_point_loss(
        pred, gt, mask, context["focal"], context["global_scale"], level=term.level,
        align_resolution=term.align_resolution, num_patches=term.num_patches, trunc=term.trunc,
        generators=context["generators"], protocol=context["protocol"],
    )


_TERM_FUNCTIONS = {
    "loc": _local_term,
    "pgm": lambda term, pred, gt, mask, context: point_gradient_loss(pred, gt, mask),
    "normal": lambda term, pred, gt, mask, context: normal_loss(pred, gt, mask),
    "gm": lambda term, pred, gt, mask, context: gradient_matching_loss(pred, gt, mask),
}
