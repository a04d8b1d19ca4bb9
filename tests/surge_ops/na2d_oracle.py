"""A float64 dense-mask 2-D neighborhood attention, written from the window rules with plain loops
(``na_oracle``'s per-axis rule; ``na_oracle.dense_na`` is the same for every rank, stride and additional keys).

Independent of ``surge_ops.na2d.reference`` on purpose: it builds the full N x N mask per axis with
Python loops straight from DESIGN section 1 and runs ordinary masked softmax attention.
"""

from __future__ import annotations

import torch

from .na_oracle import axis_mask  # noqa: F401  (the rank-generic oracle's rule, stride 1 here)


def dense_mask(X, Y, kernel_size, dilation, is_causal) -> torch.Tensor:
    mx = axis_mask(X, kernel_size[0], dilation[0], is_causal[0])
    my = axis_mask(Y, kernel_size[1], dilation[1], is_causal[1])
    return (mx[:, None, :, None] & my[None, :, None, :]).reshape(X * Y, X * Y)


def dense_na2d(q, k, v, kernel_size, dilation=(1, 1), is_causal=(False, False), scale=None):
    """[B, X, Y, H, D] float64 attention with the dense mask; kv heads may divide q heads."""
    B, X, Y, H, D = q.shape
    scale = D**-0.5 if scale is None else scale
    groups = H // k.shape[3]
    k = k.repeat_interleave(groups, dim=3)
    v = v.repeat_interleave(groups, dim=3)
    qf, kf, vf = (t.double().reshape(B, X * Y, H, D).transpose(1, 2) for t in (q, k, v))
    scores = qf @ kf.transpose(-1, -2) * scale
    scores = scores.masked_fill(~dense_mask(X, Y, kernel_size, dilation, is_causal).to(q.device), float("-inf"))
    out = torch.softmax(scores, dim=-1) @ vf
    return out.transpose(1, 2).reshape(B, X, Y, H, D)
