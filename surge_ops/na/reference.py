"""Neighborhood attention of rank 1, 2 or 3 in plain torch: the specification every backend is tested against.

Tensors are ``[B, *spatial, heads, D]`` (heads last, as NATTEN). Each query attends to the product
of its per-axis windows, whose rule (NATTEN's, stride and causal included) is :func:`axis_window`,
and to every additional key (``extra_keys`` / ``extra_values``, ``[B, n, heads_kv, D]``): one softmax
over both, which is the log-sum-exp merge of the two attentions. Queries are processed a few rows of
the first axis at a time, gathering only their windows, so memory is O(rows * k^rank * D) per chunk
and never N x N: a 512 x 512 map runs on a laptop CPU.
"""

from __future__ import annotations

import math
from typing import Iterator

import torch

from .._checks import Window

# Bytes of gathered keys (and again of values) one chunk may hold.
CHUNK_BYTES = 64 * 2**20


def empty(shape, dtype: torch.dtype, device) -> torch.Tensor:
    """Every buffer the reference leaves unwritten until it fills it (uninitialised: the tests NaN-fill
    every allocation, tests/surge_ops/kernel_checks.py poisoned_allocations)."""
    return torch.empty(shape, dtype=dtype, device=device)


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """fp32 for fp32/bf16/fp16 inputs; float64 stays float64 (so gradcheck can use the reference)."""
    return torch.promote_types(dtype, torch.float32)


def axis_window(length: int, kernel: int, dilation: int, causal: bool, device=None, *, stride: int = 1):
    """Key positions seen by every query position of one axis (NATTEN's rule).

    Returns ``index [length, kernel]`` (long, positions on the axis) and ``valid [length, kernel]``.

    Dilation splits the axis into ``dilation`` interleaved groups (``i mod d``); a query only sees
    keys of its own group, and the rules below apply to in-group coordinates ``i' = i div d`` on a
    group of ``L_g`` positions. Stride groups queries (``i' div stride``); all of a group use the
    window of its leader. Non-causal: leader = min(group start + stride // 2, L_g - 1), window start
    = clamp(leader - kernel // 2, 0, L_g - kernel): every query sees exactly ``kernel`` keys, windows
    shifted inward at the borders. Causal: leader = min(group start + stride - 1, L_g - 1), window
    [leader - kernel + 1, leader] cut to [0, i']: never a key after the query itself.
    """
    group, in_group, start = window_starts(length, kernel, dilation, causal, device, stride=stride)
    slots = start[:, None] + torch.arange(kernel, device=device)
    valid = (slots >= 0) & (slots <= in_group[:, None]) if causal else torch.ones_like(slots, dtype=torch.bool)
    index = group[:, None] + dilation * slots.clamp(min=0)
    return index, valid


def window_starts(length: int, kernel: int, dilation: int, causal: bool, device=None, *, stride: int = 1):
    """(group, in-group index, window start in group coordinates) of every position of one axis: the
    rule of :func:`axis_window` (a causal start may be negative; the slots before 0 are not keys)."""
    i = torch.arange(length, device=device)
    group, in_group = i % dilation, i // dilation
    group_length = (length - group + dilation - 1) // dilation
    first = in_group // stride * stride
    if causal:
        leader = torch.minimum(first + stride - 1, group_length - 1)
        start = leader - kernel + 1
    else:
        leader = torch.minimum(first + stride // 2, group_length - 1)
        start = torch.minimum((leader - kernel // 2).clamp(min=0), group_length - kernel)
    return group, in_group, start


def query_chunks(spatial, window: Window, bytes_per_slot: int,
                 device) -> Iterator[tuple[slice, torch.Tensor, torch.Tensor]]:
    """Yields (queries: a slice of the flattened map, its keys' flat index [Q * K], valid [Q, K]) chunk
    by chunk, a chunk being whole rows of the first axis; K is the product of the kernel sizes."""
    rank = len(spatial)
    axes = [axis_window(length, k, d, c, device, stride=s)
            for length, k, s, d, c in zip(spatial, *window)]
    map_strides = [math.prod(spatial[a + 1:]) for a in range(rank)]
    row_queries, slots = map_strides[0], math.prod(window.kernel_size)
    rows = max(1, min(spatial[0], CHUNK_BYTES // max(row_queries * slots * bytes_per_slot, 1)))
    for r0 in range(0, spatial[0], rows):
        r = slice(r0, min(r0 + rows, spatial[0]))
        flat, valid = 0, True
        for a, (index, ok) in enumerate(axes):
            if a == 0:
                index, ok = index[r], ok[r]
            shape = [1] * (2 * rank)
            shape[a], shape[rank + a] = index.shape
            flat = flat + index.view(shape) * map_strides[a]
            valid = valid & ok.view(shape)
        queries = flat.shape[:rank]
        yield slice(r.start * row_queries, r.stop * row_queries), flat.reshape(-1), valid.expand(
            *queries, *window.kernel_size).reshape(math.prod(queries), slots)


def gather_windows(t: torch.Tensor, flat_index: torch.Tensor, queries: int) -> torch.Tensor:
    """[B, N, H, D] -> the windows of ``queries`` queries, [B, Q, K, H, D], at least fp32."""
    B, _, H, D = t.shape
    windows = t[:, flat_index].to(accumulation_dtype(t.dtype))
    return windows.view(B, queries, flat_index.numel() // max(queries, 1), H, D)  # explicit: B may be 0


def softmax_weights(q: torch.Tensor, k_windows: torch.Tensor, valid: torch.Tensor, scale: float,
                    extra_keys: torch.Tensor | None = None):
    """Attention weights of queries [B, Q, H, D] over their windows [B, Q, K, H_kv, D] and the extra keys
    [B, n, H_kv, D] (seen by every query).

    Key/value heads may be fewer than query heads (grouped-query attention): query head h reads
    key/value head h // (H / H_kv), as NATTEN. Queries are grouped as [B, Q, H_kv, H / H_kv, D];
    returns (grouped queries, probs [B, Q, H_kv, G, K + n], lse [B, Q, H_kv, G]), at least fp32.
    """
    B, Q, H, D = q.shape
    kv_heads = k_windows.shape[-2]
    grouped = q.to(k_windows.dtype).view(B, Q, kv_heads, H // kv_heads, D)
    scores = torch.einsum("bqhgd,bqkhd->bqhgk", grouped, k_windows) * scale
    scores = scores.masked_fill(~valid[None, :, None, None, :], float("-inf"))
    if extra_keys is not None:
        extra = torch.einsum("bqhgd,bnhd->bqhgn", grouped, extra_keys.to(k_windows.dtype)) * scale
        scores = torch.cat([scores, extra], -1)
    lse = torch.logsumexp(scores, dim=-1)
    return grouped, torch.exp(scores - lse[..., None]), lse


def _flat(t: torch.Tensor) -> torch.Tensor:
    """[B, *spatial, H, D] -> [B, N, H, D]."""
    return t.reshape(t.shape[0], math.prod(t.shape[1:-2]), *t.shape[-2:])  # explicit: B may be 0


def na_reference(q, k, v, window: Window, scale: float, extra_keys=None, extra_values=None):
    """Neighborhood attention, differentiable through autograd. Returns (out, lse).

    ``out`` has q's shape (with v's head dim) and dtype; ``lse`` is the natural log-sum-exp of the scaled scores (window and
    extra keys), ``[B, *spatial, heads]``, in fp32 (float64 for float64 inputs). Arguments are already
    checked (see :func:`surge_ops.na2d`); ``extra_keys``/``extra_values`` are None or ``[B, n, H_kv, D]``.
    """
    spatial = q.shape[1:-2]
    qf, kf, vf = _flat(q), _flat(k), _flat(v)
    extra_v = None if extra_values is None else extra_values.to(accumulation_dtype(v.dtype))
    outs, lses = [], []
    for queries, flat, valid in query_chunks(spatial, window, 4 * max(k.shape[-1], v.shape[-1]) * k.shape[-2], q.device):
        Q = queries.stop - queries.start
        k_windows, v_windows = gather_windows(kf, flat, Q), gather_windows(vf, flat, Q)
        _, probs, lse = softmax_weights(qf[:, queries], k_windows, valid, scale, extra_keys)
        K = k_windows.shape[2]
        out = torch.einsum("bqhgk,bqkhd->bqhgd", probs[..., :K], v_windows)
        if extra_v is not None:
            out = out + torch.einsum("bqhgn,bnhd->bqhgd", probs[..., K:], extra_v)
        outs.append(out.reshape(*qf[:, queries].shape[:-1], v.shape[-1]))
        lses.append(lse.reshape(qf[:, queries].shape[:-1]))
    out_shape = (*q.shape[:-1], v.shape[-1])
    return torch.cat(outs, 1).view(out_shape).to(q.dtype), torch.cat(lses, 1).view(q.shape[:-1])


def na_reference_backward(grad_out, q, k, v, window: Window, scale: float, extra_keys=None, extra_values=None):
    """(dq, dk, dv), and (d extra_keys, d extra_values) where those are given, chunk by chunk, by the
    softmax-attention chain rule written out: dP = dO V^T, dS = P * (dP - rowsum(P * dP)),
    dQ = scale dS K, dK = scale dS^T Q, dV = P^T dO. Window gradients are scattered back onto the
    key/value maps (windows overlap); the extra keys' gradients sum over every query."""
    spatial = q.shape[1:-2]
    acc = accumulation_dtype(q.dtype)
    qf, kf, vf, gf = _flat(q), _flat(k), _flat(v), _flat(grad_out)
    dq = empty(qf.shape, acc, q.device)
    dk = torch.zeros(kf.shape, dtype=acc, device=q.device)
    dv = torch.zeros(vf.shape, dtype=acc, device=q.device)
    has_extra = extra_keys is not None
    if has_extra:
        extra_k, extra_v = extra_keys.to(acc), extra_values.to(acc)
        d_extra_k, d_extra_v = torch.zeros_like(extra_k), torch.zeros_like(extra_v)
    kv_shape = k.shape[-2:]
    for queries, flat, valid in query_chunks(spatial, window, 4 * max(k.shape[-1], v.shape[-1]) * k.shape[-2], q.device):
        Q = queries.stop - queries.start
        k_windows, v_windows = gather_windows(kf, flat, Q), gather_windows(vf, flat, Q)
        grouped_q, probs, _ = softmax_weights(qf[:, queries], k_windows, valid, scale, extra_keys)
        grouped_dout = gf[:, queries].to(acc).view(*grouped_q.shape[:-1], v.shape[-1])
        K = k_windows.shape[2]
        dprobs = torch.einsum("bqhgd,bqkhd->bqhgk", grouped_dout, v_windows)
        if has_extra:
            dprobs = torch.cat([dprobs, torch.einsum("bqhgd,bnhd->bqhgn", grouped_dout, extra_v)], -1)
        dscores = probs * (dprobs - (probs * dprobs).sum(-1, keepdim=True))
        dq_chunk = torch.einsum("bqhgk,bqkhd->bqhgd", dscores[..., :K], k_windows)
        if has_extra:
            dq_chunk = dq_chunk + torch.einsum("bqhgn,bnhd->bqhgd", dscores[..., K:], extra_k)
            d_extra_k += torch.einsum("bqhgn,bqhgd->bnhd", dscores[..., K:], grouped_q) * scale
            d_extra_v += torch.einsum("bqhgn,bqhgd->bnhd", probs[..., K:], grouped_dout)
        dq[:, queries] = (dq_chunk * scale).reshape(dq[:, queries].shape)
        dk_windows = torch.einsum("bqhgk,bqhgd->bqkhd", dscores[..., :K], grouped_q) * scale
        dv_windows = torch.einsum("bqhgk,bqhgd->bqkhd", probs[..., :K], grouped_dout)
        dk.index_add_(1, flat, dk_windows.reshape(q.shape[0], flat.numel(), *kv_shape))
        dv.index_add_(1, flat, dv_windows.reshape(q.shape[0], flat.numel(), *v.shape[-2:]))
    grads = (dq.view(q.shape).to(q.dtype), dk.view(k.shape).to(k.dtype), dv.view(v.shape).to(v.dtype))
    if has_extra:
        grads += (d_extra_k.to(extra_keys.dtype), d_extra_v.to(extra_values.dtype))
    return grads
