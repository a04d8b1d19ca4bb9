"""NATTEN 0.17's unfused ops written out with plain loops in float64, from its documented semantics.

Independent of ``surge_ops.na_unfused.reference`` on purpose. Per axis it follows the structure of NATTEN
0.17.5's naive CPU kernels (``csrc/include/natten/cpu/naive/``): a window start, an exclusive window end
(causal: the query itself), and a bias start, each by case analysis on the query's place in its
dilation group; slot ``j`` of the window is key ``start + j * dilation`` if it lies before the end, its
bias ``rpb[h, bias_start + j]``. Every (query, slot) pair is one loop iteration; autograd through these
loops gives the float64 gradients.
"""

from __future__ import annotations

import itertools
import math

import torch


def group_length(i: int, length: int, dilation: int) -> int:
    return len(range(i % dilation, length, dilation))


def window_start(i: int, length: int, kernel: int, dilation: int, causal: bool) -> int:
    """First key (map coordinate) of query i's window on one axis."""
    local, size, half = i // dilation, group_length(i, length, dilation), kernel // 2
    if causal:
        first = max(local - kernel + 1, 0)
    elif local < half:  # near the start: the window is the group's first k keys
        first = 0
    elif local + half >= size:  # near the end: its last k keys
        first = size - kernel
    else:  # centred
        first = local - half
    return i % dilation + dilation * first


def window_end(i: int, start: int, length: int, kernel: int, dilation: int, causal: bool) -> int:
    """One past the last key a slot may hold (causal: nothing after the query)."""
    return min(length, i + dilation) if causal else min(length, start + kernel * dilation)


def bias_start(i: int, length: int, kernel: int, dilation: int) -> int:
    """The bias index of slot 0 on one axis (NATTEN's ``get_pb_start``, in group coordinates)."""
    local, size, half = i // dilation, group_length(i, length, dilation), kernel // 2
    if local < half:
        return kernel - 1 - local
    if local + half >= size:
        return size - 1 - local
    return half


def neighbourhood(position, spatial, kernel, dilation, causal):
    """For one query position: [(slot index, key position or None when masked, bias index per axis)]."""
    axes = []
    for i, length, k, d, c in zip(position, spatial, kernel, dilation, causal):
        start = window_start(i, length, k, d, c)
        end = window_end(i, start, length, k, d, c)
        pb = bias_start(i, length, k, d)
        axes.append([(start + j * d if start + j * d < end else None, pb + j) for j in range(k)])
    slots = []
    for index, combo in enumerate(itertools.product(*axes)):
        keys = tuple(key for key, _ in combo)
        slots.append((index, None if None in keys else keys, tuple(bias for _, bias in combo)))
    return slots


def qk(query, key, kernel, dilation, causal, rpb=None, additional_keys=None):
    """[B, H, *spatial, K + n] in float64: window logits (+ bias), -inf where masked, then the additional keys'."""
    q, k = query.double(), key.double()
    spatial = q.shape[2:-1]
    rows = []
    for position in itertools.product(*map(range, spatial)):
        at = (slice(None), slice(None), *position)
        scores = []
        for _, keys, bias in neighbourhood(position, spatial, kernel, dilation, causal):
            if keys is None:
                scores.append(torch.full(q.shape[:2], float("-inf"), dtype=torch.float64))
                continue
            score = (q[at] * k[(slice(None), slice(None), *keys)]).sum(-1)
            if rpb is not None:
                score = score + rpb.double()[(slice(None), *bias)]
            scores.append(score)
        if additional_keys is not None:
            scores += list((q[at][:, :, None, :] * additional_keys.double()).sum(-1).unbind(-1))
        rows.append(torch.stack(scores, -1))
    return torch.stack(rows, 2).reshape(*q.shape[:-1], len(rows[0][0, 0]))


def av(attn, value, kernel, dilation, causal, additional_values=None):
    """[B, H, *spatial, D] in float64: the window slots' weights times their values (masked slots skipped)
    plus the additional slots' weights times the additional values."""
    a, v = attn.double(), value.double()
    spatial, K = v.shape[2:-1], math.prod(kernel)
    rows = []
    for position in itertools.product(*map(range, spatial)):
        at = (slice(None), slice(None), *position)
        out = torch.zeros(v.shape[:2] + v.shape[-1:], dtype=torch.float64)
        for index, keys, _ in neighbourhood(position, spatial, kernel, dilation, causal):
            if keys is not None:
                out = out + a[at][:, :, index, None] * v[(slice(None), slice(None), *keys)]
        if additional_values is not None:
            out = out + (a[at][:, :, K:, None] * additional_values.double()).sum(2)
        rows.append(out)
    return torch.stack(rows, 2).reshape(v.shape)


def dense_mask_and_bias(spatial, kernel, dilation, causal, rpb):
    """Bool [N, N] (query sees key) and float64 [H, N, N] (the bias of each pair it sees, 0 elsewhere) over
    the flattened map: the same neighbourhood, written as dense attention with an explicit mask."""
    positions = list(itertools.product(*map(range, spatial)))
    flat = {p: n for n, p in enumerate(positions)}
    N = len(positions)
    mask = torch.zeros(N, N, dtype=torch.bool)
    bias = torch.zeros(rpb.shape[0] if rpb is not None else 1, N, N, dtype=torch.float64)
    for n, position in enumerate(positions):
        for _, keys, index in neighbourhood(position, spatial, kernel, dilation, causal):
            if keys is not None:
                mask[n, flat[keys]] = True
                if rpb is not None:
                    bias[:, n, flat[keys]] = rpb.double()[(slice(None), *index)]
    return mask, bias
