"""NATTEN 0.17's unfused neighborhood-attention ops in plain torch: the specification the Triton backend is
tested against.

Tensors are heads-first, as NATTEN 0.17's: ``query``/``key``/``value`` ``[B, heads, *spatial, D]``,
attention weights ``[B, heads, *spatial, K + n]`` with ``K = prod(kernel_size)`` window slots followed by
one slot per additional key. Per axis (NATTEN 0.17's naive kernels, ``get_window_start`` and
``get_pb_start`` in ``csrc/include/natten/cpu/naive/natten_cpu_commons.h`` at v0.17.5), for a query at
``i`` on an axis of length ``L``, odd kernel ``k``, dilation ``d``: the axis splits into ``d`` groups
(``g = i mod d``, in-group index ``i' = i div d``, group length ``L_g = ceil((L - g) / d)``) and

- non-causal: the window starts at ``s = clamp(i' - k div 2, 0, L_g - k)``, slot ``j`` is key ``s + j``
  (in group coordinates): shifted inward at the borders, every slot a key;
- causal: ``s = max(i' - k + 1, 0)``; slot ``j`` is key ``s + j`` when ``s + j <= i'``, else masked
  (``-inf`` in ``qk``, skipped by ``av``). Near the origin the *first* ``i' + 1`` slots are the keys;
- the relative positional bias ``rpb [heads, 2k - 1, ...]`` adds ``rpb[h, (s + j) - i' + k - 1]`` per
  axis: the in-group offset of key from query, shifted to ``0 .. 2k - 2`` (no bias with causal axes);
- the slots of the neighbourhood run row-major over the axes' slots (last axis fastest).

Memory is O(N K): the attention tensor itself, and the keys of a few rows of the first axis at a time.
"""

from __future__ import annotations

import math
from typing import Iterator, NamedTuple

import torch

# Bytes of gathered keys (or values) one chunk of queries may hold.
CHUNK_BYTES = 64 * 2**20


class UnfusedWindow(NamedTuple):
    """An unfused op's neighbourhood, one entry per spatial axis (NATTEN 0.17 has no stride)."""

    kernel_size: tuple[int, ...]
    dilation: tuple[int, ...]
    is_causal: tuple[bool, ...]


def empty(shape, dtype: torch.dtype, device) -> torch.Tensor:
    """Every buffer the reference leaves unwritten until it fills it (uninitialised: the tests NaN-fill
    every allocation, tests/surge_ops/kernel_checks.py poisoned_allocations)."""
    return torch.empty(shape, dtype=dtype, device=device)


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """fp32 for fp32/bf16/fp16 inputs; float64 stays float64 (so gradcheck can use the reference)."""
    return torch.promote_types(dtype, torch.float32)


def axis_slots(length: int, kernel: int, dilation: int, causal: bool, device=None):
    """Per query position of one axis: its slots' key positions ``[length, kernel]`` (long, on the axis),
    which are keys (``valid``, bool) and their relative-position-bias index (``0 .. 2 kernel - 2``)."""
    i = torch.arange(length, device=device)
    group, local = i % dilation, i // dilation
    group_length = (length - group + dilation - 1) // dilation
    if causal:
        start = (local - kernel + 1).clamp(min=0)
    else:
        start = torch.minimum((local - kernel // 2).clamp(min=0), group_length - kernel)
    slots = start[:, None] + torch.arange(kernel, device=device)
    valid = slots <= local[:, None] if causal else torch.ones_like(slots, dtype=torch.bool)
    return group[:, None] + dilation * slots, valid, slots - local[:, None] + kernel - 1


def chunks(spatial, window: UnfusedWindow, bytes_per_slot: int, device) -> Iterator[tuple]:
    """Yields (queries: a slice of the flattened map, their keys' flat index ``[Q, K]``, valid ``[Q, K]``,
    flat rpb index ``[Q, K]`` into ``rpb[h].flatten()``), a chunk being whole rows of the first axis."""
    rank = len(spatial)
    axes = [axis_slots(length, k, d, c, device) for length, k, d, c in zip(spatial, *window)]
    map_strides = [math.prod(spatial[a + 1:]) for a in range(rank)]
    bias_strides = [math.prod(2 * k - 1 for k in window.kernel_size[a + 1:]) for a in range(rank)]
    K = math.prod(window.kernel_size)
    rows = max(1, min(spatial[0], CHUNK_BYTES // max(map_strides[0] * K * bytes_per_slot, 1)))
    for r0 in range(0, spatial[0], rows):
        r = slice(r0, min(r0 + rows, spatial[0]))
        index, valid, bias = 0, True, 0
        for a, table in enumerate(axes):
            shape = [1] * (2 * rank)
            shape[a], shape[rank + a] = -1, window.kernel_size[a]
            at, ok, rel = (t[r] if a == 0 else t for t in table)
            index = index + at.view(shape) * map_strides[a]
            valid = valid & ok.view(shape)
            bias = bias + rel.view(shape) * bias_strides[a]
        Q = (r.stop - r.start) * map_strides[0]
        yield (slice(r.start * map_strides[0], r.stop * map_strides[0]), index.reshape(Q, K),
               valid.expand(index.shape).reshape(Q, K), bias.reshape(Q, K))


def _flat(t: torch.Tensor) -> torch.Tensor:
    """[B, H, *spatial, C] -> [B, H, N, C]."""
    return t.reshape(*t.shape[:2], math.prod(t.shape[2:-1]), t.shape[-1])


def _windows(t: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """The rows of ``t [B, H, N, C]`` at ``index [Q, K]``: ``[B, H, Q, K, C]`` in the accumulation dtype."""
    return t[:, :, index.flatten()].to(accumulation_dtype(t.dtype)).view(*t.shape[:2], *index.shape, t.shape[-1])


def _chunks_of(t: torch.Tensor, window: UnfusedWindow):
    """The chunks for the map of ``t [B, H, *spatial, C]``, sized for ``t``'s gathered rows."""
    return chunks(t.shape[2:-1], window, 4 * t.shape[-1] * t.shape[1], t.device)


def qk_forward(query, key, rpb, extra_keys, window: UnfusedWindow) -> torch.Tensor:
    """``attn [B, H, *spatial, K + n]``: ``query . key`` over each window (``-inf`` at masked slots) plus the
    bias, then ``query . extra_key`` for every additional key. ``rpb``: ``[H, 2k - 1, ...]`` or empty (none);
    ``extra_keys``: ``[B, H, n, D]`` (``n = 0``: none)."""
    acc = accumulation_dtype(query.dtype)
    K, n = math.prod(window.kernel_size), extra_keys.shape[2]
    qf, kf = _flat(query).to(acc), _flat(key)
    attn = empty((*qf.shape[:3], K + n), query.dtype, query.device)
    bias = rpb.reshape(rpb.shape[0], -1).to(acc) if rpb.numel() else None
    for queries, index, valid, rel in _chunks_of(key, window):
        scores = torch.einsum("bhqd,bhqkd->bhqk", qf[:, :, queries], _windows(kf, index))
        if bias is not None:
            scores = scores + bias[:, rel]
        attn[:, :, queries, :K] = scores.masked_fill(~valid, float("-inf")).to(attn.dtype)
    if n:
        attn[..., K:] = torch.einsum("bhqd,bhnd->bhqn", qf, extra_keys.to(acc)).to(attn.dtype)
    return attn.view(*query.shape[:-1], K + n)


def qk_backward(grad_attn, query, key, rpb, extra_keys, window: UnfusedWindow):
    """(d query, d key, d rpb, d extra_keys) of :func:`qk_forward`; masked slots carry no gradient."""
    acc = accumulation_dtype(query.dtype)
    K, n = math.prod(window.kernel_size), extra_keys.shape[2]
    qf, kf, gf = _flat(query).to(acc), _flat(key), _flat(grad_attn).to(acc)
    dq = empty(qf.shape, acc, query.device)
    dk = torch.zeros(kf.shape, dtype=acc, device=query.device)
    drpb = torch.zeros(rpb.shape[0], rpb[0].numel(), dtype=acc, device=query.device) if rpb.numel() else None
    for queries, index, valid, rel in _chunks_of(key, window):
        grad = torch.where(valid, gf[:, :, queries, :K], 0)
        dq[:, :, queries] = torch.einsum("bhqk,bhqkd->bhqd", grad, _windows(kf, index))
        dk.index_add_(2, index.flatten(), torch.einsum("bhqk,bhqd->bhqkd", grad, qf[:, :, queries]).flatten(2, 3))
        if drpb is not None:
            drpb.index_add_(1, rel.flatten(), grad.sum(0).flatten(1))
    d_extra = extra_keys.new_zeros(extra_keys.shape)
    if n:
        dq += torch.einsum("bhqn,bhnd->bhqd", gf[..., K:], extra_keys.to(acc))
        d_extra = torch.einsum("bhqn,bhqd->bhnd", gf[..., K:], qf).to(extra_keys.dtype)
    drpb = rpb.new_zeros(rpb.shape) if drpb is None else drpb.view(rpb.shape).to(rpb.dtype)
    return dq.view(query.shape).to(query.dtype), dk.view(key.shape).to(key.dtype), drpb, d_extra


def av_forward(attn, value, extra_values, window: UnfusedWindow) -> torch.Tensor:
    """``out [B, H, *spatial, D]``: the window slots' weights times their values (masked slots skipped,
    whatever they hold) plus the additional slots' weights times ``extra_values [B, H, n, D]``."""
    acc = accumulation_dtype(value.dtype)
    K, n = math.prod(window.kernel_size), extra_values.shape[2]
    af, vf = _flat(attn).to(acc), _flat(value)
    out = empty(vf.shape, value.dtype, value.device)
    for queries, index, valid, _ in _chunks_of(value, window):
        weights = torch.where(valid, af[:, :, queries, :K], 0)
        result = torch.einsum("bhqk,bhqkd->bhqd", weights, _windows(vf, index))
        if n:
            result = result + torch.einsum("bhqn,bhnd->bhqd", af[:, :, queries, K:], extra_values.to(acc))
        out[:, :, queries] = result.to(out.dtype)
    return out.view(value.shape)


def av_backward(grad_out, attn, value, extra_values, window: UnfusedWindow):
    """(d attn, d value, d extra_values) of :func:`av_forward`; masked slots get a zero gradient (NATTEN's)."""
    acc = accumulation_dtype(value.dtype)
    K, n = math.prod(window.kernel_size), extra_values.shape[2]
    af, vf, gf = _flat(attn).to(acc), _flat(value), _flat(grad_out).to(acc)
    dattn = empty(af.shape, acc, value.device)
    dv = torch.zeros(vf.shape, dtype=acc, device=value.device)
    for queries, index, valid, _ in _chunks_of(value, window):
        g = gf[:, :, queries]
        dattn[:, :, queries, :K] = torch.where(valid, torch.einsum("bhqd,bhqkd->bhqk", g, _windows(vf, index)), 0)
        weights = torch.where(valid, af[:, :, queries, :K], 0)
        dv.index_add_(2, index.flatten(), torch.einsum("bhqk,bhqd->bhqkd", weights, g).flatten(2, 3))
    d_extra = extra_values.new_zeros(extra_values.shape)
    if n:
        dattn[..., K:] = torch.einsum("bhqd,bhnd->bhqn", gf, extra_values.to(acc))
        d_extra = torch.einsum("bhqn,bhqd->bhnd", af[..., K:], gf).to(extra_values.dtype)
    return dattn.view(attn.shape).to(attn.dtype), dv.view(value.shape).to(value.dtype), d_extra
