"""Argument checks of the public geometry functions (``depth_to_points``, ``point_map_normals``,
``recover_focal_shift``): shapes, dtypes and the given focal's values, read on the host; errors name
the argument (``surge.validation``'s ``InvalidType`` / ``InvalidValue``)."""

from __future__ import annotations

import torch
from torch import Tensor

from .. import validation as check


def _shape(tensor: Tensor) -> str:
    return f"shape {tuple(tensor.shape)}"


def floating_tensor(name: str, value, layout: str, min_dims: int) -> Tensor:
    """A floating-point ``torch.Tensor`` of at least ``min_dims`` dims (``layout`` describes them)."""
    if not isinstance(value, Tensor):
        hint = " (convert it with torch.from_numpy)" if type(value).__module__ == "numpy" else ""
        raise check.InvalidType(name, f"must be a torch.Tensor {layout}{hint}", shown=type(value).__name__)
    if not value.is_floating_point():
        raise check.InvalidType(name, f"must be a floating-point tensor {layout}", shown=f"dtype {value.dtype}")
    if value.dim() < min_dims:
        raise check.InvalidValue(name, f"must be {layout}", shown=_shape(value))
    return value


def point_map(name: str, value, min_side: int = 1) -> Tensor:
    """``[..., H, W, 3]`` floating point, H and W >= ``min_side``."""
    layout = "[..., H, W, 3]"
    points = floating_tensor(name, value, layout, 3)
    if points.shape[-1] != 3:
        raise check.InvalidValue(name, f"must be {layout} (x, y, z last)", shown=_shape(points))
    if min(points.shape[-3:-1]) < min_side:
        raise check.InvalidValue(name, f"must be {layout} with H and W >= {min_side}", shown=_shape(points))
    return points


def mask_for(name: str, mask, shape: torch.Size, of: str) -> Tensor | None:
    """None, or a bool tensor of exactly ``shape`` (that of ``of`` without its last dim)."""
    if mask is None:
        return None
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        shown = f"dtype {mask.dtype}" if isinstance(mask, Tensor) else type(mask).__name__
        raise check.InvalidType(name, "must be None or a bool tensor", shown=shown)
    if mask.shape != shape:
        raise check.InvalidValue(name, f"must have the shape of {of} without its last dim, {tuple(shape)}", shown=_shape(mask))
    return mask


def intrinsics_for(name: str, intrinsics, batch: torch.Size) -> Tensor:
    """``[..., 3, 3]`` floating point whose leading dims broadcast with ``batch``."""
    layout = "[..., 3, 3]"
    intrinsics = floating_tensor(name, intrinsics, layout, 2)
    if intrinsics.shape[-2:] != (3, 3):
        raise check.InvalidValue(name, f"must be {layout}", shown=_shape(intrinsics))
    try:
        torch.broadcast_shapes(intrinsics.shape[:-2], batch)
    except RuntimeError:
        raise check.InvalidValue(name, f"must have leading dims that broadcast with the depth's {tuple(batch)}",
                                 shown=_shape(intrinsics)) from None
    return intrinsics


def focal_for(name: str, focal, batch: torch.Size) -> None:
    """None, or positive finite focal lengths (relative to the half diagonal) broadcasting to ``batch``."""
    if focal is None:
        return
    values = torch.as_tensor(focal).detach()
    if values.is_complex() or values.dtype == torch.bool or not bool(((values > 0) & torch.isfinite(values)).all()):
        raise check.InvalidValue(name, "must be None or positive finite values (relative to the half diagonal)",
                                 shown=check.show(focal) if values.numel() != 1 else repr(values.item()))
    try:
        torch.broadcast_shapes(values.shape, batch)
    except RuntimeError:
        raise check.InvalidValue(name, f"must broadcast to the batch {tuple(batch)}", shown=_shape(values)) from None
