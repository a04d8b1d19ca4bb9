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


class Window(NamedTuple):
    """A neighbourhood of rank 1, 2 or 3, normalised: one entry per spatial axis; ``stride`` is NATTEN's
    (queries grouped per axis, each group attending to its leader's window)."""

    kernel_size: tuple[int, ...]
    stride: tuple[int, ...]
    dilation: tuple[int, ...]
    is_causal: tuple[bool, ...]

    @classmethod
    def of(cls, nb: "Neighborhood | Window") -> "Window":
        """``nb`` as a Window (a 2-D :class:`Neighborhood` has stride 1)."""
        if type(nb) is cls:
            return nb
        return cls(nb.kernel_size, (1,) * len(nb.kernel_size), nb.dilation, nb.is_causal)

    def plain(self) -> "Neighborhood | None":
        """The 2-D kernels' :class:`Neighborhood` where this window is one they take (rank 2, stride 1)."""
        if len(self.kernel_size) == 2 and self.stride == (1, 1):
            return Neighborhood(self.kernel_size, self.dilation, self.is_causal)
        return None


_AXES = {1: "a 1-tuple", 2: "a pair", 3: "a triple"}


def per_axis(value, name: str, kind: type, rank: int = 2) -> tuple:
    """An int/bool or a per-axis tuple of ``rank`` of them, as a tuple of Python ints/bools."""
    if type(value) is kind:  # the common cases first (host time per op call)
        return (value,) * rank
    if type(value) is tuple and len(value) == rank and all(type(item) is kind for item in value):
        return value
    item_check = check.boolean if kind is bool else check.integer
    noun, article = ("bool", "a") if kind is bool else ("int", "an")
    what = f"{article} {noun} or {_AXES[rank]} of {noun}s"
    if isinstance(value, (list, tuple)):
        if len(value) != rank:
            raise InvalidValue(name, f"must be {what}", value)
        items = value
    else:
        items = (value,) * rank
    try:
        return tuple(item_check(name, item) for item in items)
    except InvalidType:
        raise InvalidType(name, f"must be {what}", value) from None


def pair(value, name: str, kind: type) -> tuple:
    """An int/bool or a per-axis pair of them, as a 2-tuple of Python ints/bools."""
    return per_axis(value, name, kind, 2)


def neighborhood(kernel_size, dilation, is_causal, spatial: Sequence[int]) -> Neighborhood:
    kernel = pair(kernel_size, "kernel_size", int)
    dil = pair(dilation, "dilation", int)
    causal = pair(is_causal, "is_causal", bool)
    _fits(kernel, (1, 1), dil, spatial, kernel_size, 1, dilation)
    return Neighborhood(kernel, dil, causal)


def window(kernel_size, stride, dilation, is_causal, spatial: Sequence[int]) -> Window:
    """NATTEN's neighbourhood arguments for a map of shape ``spatial`` (its rank is the op's), checked by
    NATTEN's rules: kernel >= 2, stride and dilation >= 1 (None meaning 1; ``is_causal=None`` False),
    kernel * dilation within the map and stride <= kernel on every axis."""
    rank = len(spatial)
    kernel = per_axis(kernel_size, "kernel_size", int, rank)
    strides = per_axis(1 if stride is None else stride, "stride", int, rank)
    dil = per_axis(1 if dilation is None else dilation, "dilation", int, rank)
    causal = per_axis(False if is_causal is None else is_causal, "is_causal", bool, rank)
    _fits(kernel, strides, dil, spatial, kernel_size, stride, dilation)
    return Window(kernel, strides, dil, causal)


def _fits(kernel, strides, dil, spatial, kernel_size, stride, dilation) -> None:
    for axis, (k, s, d, length) in enumerate(zip(kernel, strides, dil, spatial)):
        if k < 2:
            raise InvalidValue("kernel_size", "must be >= 2 on every axis", kernel_size)
        if s < 1:
            raise InvalidValue("stride", "must be >= 1 on every axis", stride)
        if d < 1:
            raise InvalidValue("dilation", "must be >= 1 on every axis", dilation)
        if k * d > length:
            raise InvalidValue("kernel_size * dilation", f"must fit the map's axis {axis} of length {length}",
                               shown=f"{k} * {d} = {k * d}")
        if s > k:
            raise InvalidValue("stride", f"must be <= kernel_size {tuple(kernel)} on every axis", stride)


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
