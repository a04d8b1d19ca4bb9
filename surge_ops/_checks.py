"""Argument checks shared by the ops: every error names the argument it is about, shows the value and
says what is allowed (scalar checks are the shared ones of ``_validation``)."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch

from . import _validation as check
from ._validation import InvalidType, InvalidValue


class Neighborhood(NamedTuple):
    """A 2-D neighbourhood, normalised: one entry per spatial axis (X, Y)."""

    kernel_size: tuple[int, int]
    dilation: tuple[int, int]
    is_causal: tuple[bool, bool]


def pair(value, name: str, kind: type) -> tuple:
    """An int/bool or a per-axis pair of them, as a 2-tuple of Python ints/bools."""
    item_check = check.boolean if kind is bool else check.integer
    what = "a bool or a pair of bools" if kind is bool else "an int or a pair of ints"
    if isinstance(value, (list, tuple)):
        if len(value) != 2:
            raise InvalidValue(name, f"must be {what}", value)
        items = value
    else:
        items = (value, value)
    try:
        return tuple(item_check(name, item) for item in items)
    except InvalidType:
        raise InvalidType(name, f"must be {what}", value) from None


def neighborhood(kernel_size, dilation, is_causal, spatial: Sequence[int]) -> Neighborhood:
    kernel = pair(kernel_size, "kernel_size", int)
    dil = pair(dilation, "dilation", int)
    causal = pair(is_causal, "is_causal", bool)
    for axis, (k, d, length) in enumerate(zip(kernel, dil, spatial)):
        if k < 2:
            raise InvalidValue("kernel_size", "must be >= 2 on every axis", kernel_size)
        if d < 1:
            raise InvalidValue("dilation", "must be >= 1 on every axis", dilation)
        if k * d > length:
            raise InvalidValue("kernel_size * dilation", f"must fit the map's axis {axis} of length {length}",
                               shown=f"{k} * {d} = {k * d}")
    return Neighborhood(kernel, dil, causal)


def floating(tensor: torch.Tensor, name: str) -> None:
    if not isinstance(tensor, torch.Tensor):
        raise InvalidType(name, "must be a torch.Tensor", tensor, shown=type(tensor).__name__)
    if not tensor.is_floating_point():
        raise InvalidType(name, "must be a floating-point tensor", tensor, shown=f"dtype {tensor.dtype}")


def at_least_one(name: str, size: int, what: str, shape) -> None:
    """A dimension that must not be empty (heads, head dim, channels): 0 has no meaning there."""
    if size < 1:
        raise InvalidValue(name, f"must have {what} >= 1", shape, shown=f"shape {tuple(shape)}")


def same_device_dtype(tensors: dict[str, torch.Tensor]) -> None:
    (first_name, first), *rest = tensors.items()
    for name, t in rest:
        if t.device != first.device:
            raise InvalidValue(name, f"must be on {first_name}'s device {first.device}", t, shown=f"{t.device}")
        if t.dtype != first.dtype:
            raise InvalidType(name, f"must have {first_name}'s dtype {first.dtype}", t, shown=f"{t.dtype}")


def resolve_scale(scale, head_dim: int) -> float:
    """``None`` means ``head_dim ** -0.5``; otherwise any finite number (0 is honoured)."""
    if scale is None:
        return head_dim**-0.5
    return check.real("scale", scale)


def empty_batch(tensor: torch.Tensor) -> bool:
    """A batch of no samples: every op answers it with an empty result through its reference backend
    (the kernels cannot launch an empty grid, and there is nothing to compute)."""
    return tensor.shape[0] == 0
