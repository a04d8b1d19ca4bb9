"""A float64 dense-mask neighborhood attention of any rank, written from NATTEN's rules with plain loops.

Independent of ``surge_ops.na.reference`` on purpose: per axis it builds the full L x L mask with
Python loops straight from DESIGN section 1 (NATTEN's flex mask: stride groups use their leader's
window; causal windows end at the query), takes the product over the axes, appends every additional
key as seen by every query, and runs ordinary masked softmax attention over all of it.
"""

from __future__ import annotations

import math

import torch


def axis_mask(length: int, kernel: int, dilation: int, causal: bool, stride: int = 1) -> torch.Tensor:
    """Bool [length, length]: query i sees key j."""
    mask = torch.zeros(length, length, dtype=torch.bool)
    for i in range(length):
        group, local = i % dilation, i // dilation
        group_length = len(range(group, length, dilation))
        first = local // stride * stride  # the first query of i's stride group
        if causal:
            leader = min(first + stride - 1, group_length - 1)
            keys = [j for j in range(local + 1) if leader - j < kernel]
        else:
            leader = min(first + stride // 2, group_length - 1)
            start = min(max(leader - kernel // 2, 0), group_length - kernel)
            keys = range(start, start + kernel)
        for j in keys:
            mask[i, group + dilation * j] = True
    return mask


def dense_mask(spatial, kernel_size, stride, dilation, is_causal) -> torch.Tensor:
    """Bool [N, N] over the flattened map (row-major): the product of the axes' masks."""
    mask = torch.ones(1, 1, dtype=torch.bool)
    for length, k, s, d, c in zip(spatial, kernel_size, stride, dilation, is_causal):
        axis = axis_mask(length, k, d, c, s)
        n = mask.shape[0]
        mask = (mask[:, None, :, None] & axis[None, :, None, :]).reshape(n * length, n * length)
    return mask


def dense_na(q, k, v, kernel_size, stride=None, dilation=None, is_causal=None, scale=None,
             additional_keys=None, additional_values=None):
    """(out, lse) in float64 for ``[B, *spatial, H, D]`` tensors (value's head dim may differ); per-axis
    tuples; kv heads may divide q heads.
    lse is the natural log-sum-exp, ``[B, *spatial, H]``."""
    B, *spatial, H, D = q.shape
    rank = len(spatial)
    stride = stride or (1,) * rank
    dilation = dilation or (1,) * rank
    is_causal = is_causal or (False,) * rank
    scale = D**-0.5 if scale is None else scale
    N, groups = math.prod(spatial), H // k.shape[-2]
    qf = q.double().reshape(B, N, H, D)
    kf, vf = (t.double().reshape(B, N, *t.shape[-2:]) for t in (k, v))
    mask = dense_mask(spatial, kernel_size, stride, dilation, is_causal)
    if additional_keys is not None:
        kf = torch.cat([kf, additional_keys.double()], 1)
        vf = torch.cat([vf, additional_values.double()], 1)
        mask = torch.cat([mask, torch.ones(N, additional_keys.shape[1], dtype=torch.bool)], 1)
    kf, vf = kf.repeat_interleave(groups, 2), vf.repeat_interleave(groups, 2)
    scores = torch.einsum("bqhd,bkhd->bhqk", qf, kf) * scale
    scores = scores.masked_fill(~mask.to(q.device), float("-inf"))
    out = torch.einsum("bhqk,bkhd->bqhd", torch.softmax(scores, -1), vf)
    lse = torch.logsumexp(scores, -1).transpose(1, 2)
    return out.reshape(B, *spatial, H, v.shape[-1]), lse.reshape(B, *spatial, H)
