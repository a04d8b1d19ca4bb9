"""2-D neighborhood attention in plain torch: the rank-generic specification (``surge_ops.na.reference``)
on ``[B, X, Y, heads, D]`` tensors and the 2-D kernels' :class:`~surge_ops._checks.Neighborhood`.

The window rule (NATTEN's) is :func:`axis_window`; memory is O(rows * Y * k^2 * D) per chunk and
never N x N, so a 512 x 512 map runs on a laptop CPU.
"""

from __future__ import annotations

import torch

from .._checks import Neighborhood, Window
from ..na.reference import CHUNK_BYTES, accumulation_dtype, axis_window, na_reference, na_reference_backward

__all__ = ["CHUNK_BYTES", "accumulation_dtype", "axis_window", "na2d_reference", "na2d_reference_backward"]


def na2d_reference(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, nb: Neighborhood, scale: float):
    """Neighborhood attention, differentiable through autograd. Returns (out, lse).

    ``out`` has q's shape and dtype; ``lse`` is the log-sum-exp of the scaled scores,
    ``[B, X, Y, heads]``, in fp32 (float64 for float64 inputs). Arguments are already checked (see :func:`surge_ops.na2d`).
    """
    return na_reference(q, k, v, Window.of(nb), scale)


def na2d_reference_backward(grad_out, q, k, v, nb: Neighborhood, scale: float):
    """(dq, dk, dv) chunk by chunk (:func:`surge_ops.na.reference.na_reference_backward`)."""
    return na_reference_backward(grad_out, q, k, v, Window.of(nb), scale)
