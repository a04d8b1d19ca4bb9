"""Neighborhood attention in plain torch: the specification every kernel is tested against.

Tensors are ``[B, X, Y, heads, D]`` (heads last, as NATTEN). Each query attends to a
``kx x ky`` window of keys; the window rule (NATTEN's) lives in :func:`axis_window`. Queries are
processed a few rows at a time, gathering only their windows, so memory is O(rows * Y * k^2 * D)
per chunk and never N x N: a 512 x 512 map runs on a laptop CPU.
"""

from __future__ import annotations

from typing import Iterator

import torch

from .._checks import Neighborhood

# Bytes of gathered keys (and again of values) one chunk may hold.
CHUNK_BYTES = 64 * 2**20


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """fp32 for fp32/bf16/fp16 inputs; float64 stays float64 (so gradcheck can use the reference)."""
    return torch.promote_types(dtype, torch.float32)


def axis_window(length: int, kernel: int, dilation: int, causal: bool, device=None):
    """Key positions seen by every query position of one axis.

    Returns ``index [length, kernel]`` (long, positions on the axis) and ``valid [length, kernel]``.

    Dilation splits the axis into ``dilation`` interleaved groups (``i mod d``); a query only sees
    keys of its own group, and the rules below apply to in-group coordinates ``i div d``.
    Non-causal windows are shifted inward at the borders so that every query sees exactly
    ``kernel`` keys: start = clamp(i - kernel // 2, 0, group_length - kernel). Causal windows end at
    the query and are not shifted: [i - kernel + 1, i], slots before the origin are invalid.
    """
    i = torch.arange(length, device=device)
    group, in_group = i % dilation, i // dilation
    group_length = (length - group + dilation - 1) // dilation
    if causal:
        start = in_group - kernel + 1
    else:
        start = torch.minimum((in_group - kernel // 2).clamp(min=0), group_length - kernel)
    slots = start[:, None] + torch.arange(kernel, device=device)
    valid = slots >= 0
    index = group[:, None] + dilation * slots.clamp(min=0)
    return index, valid


def row_chunks(shape, nb: Neighborhood, element_bytes: int, device) -> Iterator[tuple[slice, torch.Tensor, torch.Tensor]]:
    """Yields (query rows, flat key index [R*Y*kx*ky], valid [R, Y, kx*ky]) chunk by chunk."""
    _, X, Y, _, _ = shape
    (kx, ky), (dx, dy), (cx, cy) = nb
    index_x, valid_x = axis_window(X, kx, dx, cx, device)
    index_y, valid_y = axis_window(Y, ky, dy, cy, device)
    bytes_per_row = Y * kx * ky * element_bytes
    rows = max(1, min(X, CHUNK_BYTES // max(bytes_per_row, 1)))
    for r0 in range(0, X, rows):
        r = slice(r0, min(r0 + rows, X))
        flat = index_x[r, None, :, None] * Y + index_y[None, :, None, :]  # [R, Y, kx, ky]
        valid = valid_x[r, None, :, None] & valid_y[None, :, None, :]
        R = flat.shape[0]
        yield r, flat.reshape(-1), valid.reshape(R, Y, kx * ky)


def gather_windows(t: torch.Tensor, flat_index: torch.Tensor, rows: int) -> torch.Tensor:
    """[B, X, Y, H, D] -> the windows of ``rows`` query rows, [B, R, Y, k*k, H, D], at least fp32."""
    B, X, Y, H, D = t.shape
    windows = t.reshape(B, X * Y, H, D)[:, flat_index].to(accumulation_dtype(t.dtype))
    return windows.view(B, rows, Y, flat_index.numel() // (rows * Y), H, D)  # explicit: B may be 0


def softmax_weights(q: torch.Tensor, k_windows: torch.Tensor, valid: torch.Tensor, scale: float):
    """Attention weights of queries [B, R, Y, H, D] over their windows [B, R, Y, k*k, H_kv, D].

    Key/value heads may be fewer than query heads (grouped-query attention): query head h reads
    key/value head h // (H / H_kv), as NATTEN. Queries are grouped as [B, R, Y, H_kv, H / H_kv, D];
    returns (grouped queries, probs [B, R, Y, H_kv, G, k*k], lse [B, R, Y, H_kv, G]), at least fp32.
    """
    B, R, Y, H, D = q.shape
    kv_heads = k_windows.shape[-2]
    grouped = q.to(k_windows.dtype).view(B, R, Y, kv_heads, H // kv_heads, D)
    scores = torch.einsum("bryhgd,brykhd->bryhgk", grouped, k_windows) * scale
    scores = scores.masked_fill(~valid[None, :, :, None, None, :], float("-inf"))
    lse = torch.logsumexp(scores, dim=-1)
    return grouped, torch.exp(scores - lse[..., None]), lse


def attend(q: torch.Tensor, k_windows: torch.Tensor, v_windows: torch.Tensor, valid: torch.Tensor, scale: float):
    """Softmax attention over gathered windows, fp32: (out [B, R, Y, H, D], lse [B, R, Y, H])."""
    _, probs, lse = softmax_weights(q, k_windows, valid, scale)
    out = torch.einsum("bryhgk,brykhd->bryhgd", probs, v_windows)
    return out.reshape(q.shape), lse.reshape(q.shape[:-1])


def na2d_reference(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, nb: Neighborhood, scale: float):
    """Neighborhood attention, differentiable through autograd. Returns (out, lse).

    ``out`` has q's shape and dtype; ``lse`` is the log-sum-exp of the scaled scores,
    ``[B, X, Y, heads]``, in fp32 (float64 for float64 inputs). Arguments are already checked (see :func:`surge_ops.na2d`).
    """
    outs, lses = [], []
    for rows, flat, valid in row_chunks(q.shape, nb, 4 * k.shape[-1] * k.shape[-2], q.device):
        R = rows.stop - rows.start
        out, lse = attend(q[:, rows], gather_windows(k, flat, R), gather_windows(v, flat, R), valid, scale)
        outs.append(out)
        lses.append(lse)
    return torch.cat(outs, 1).to(q.dtype), torch.cat(lses, 1)


def na2d_reference_backward(grad_out, q, k, v, nb: Neighborhood, scale: float):
    """(dq, dk, dv) chunk by chunk, by the softmax-attention chain rule written out:
    dP = dO V^T, dS = P * (dP - rowsum(P * dP)), dQ = scale dS K, dK = scale dS^T Q, dV = P^T dO.
    Window gradients are scattered back onto the key/value maps (windows overlap)."""
    B, X, Y, H, D = q.shape
    kv_shape = k.shape[3:]
    acc = accumulation_dtype(q.dtype)
    dq = torch.empty(q.shape, dtype=acc, device=q.device)
    dk = torch.zeros((B, X * Y) + kv_shape, dtype=acc, device=q.device)
    dv = torch.zeros_like(dk)
    for rows, flat, valid in row_chunks(q.shape, nb, 4 * D * k.shape[-2], q.device):
        R = rows.stop - rows.start
        k_windows, v_windows = gather_windows(k, flat, R), gather_windows(v, flat, R)
        grouped_q, probs, _ = softmax_weights(q[:, rows], k_windows, valid, scale)
        grouped_dout = grad_out[:, rows].to(acc).view(grouped_q.shape)
        dprobs = torch.einsum("bryhgd,brykhd->bryhgk", grouped_dout, v_windows)
        dscores = probs * (dprobs - (probs * dprobs).sum(-1, keepdim=True))
        dq[:, rows] = (torch.einsum("bryhgk,brykhd->bryhgd", dscores, k_windows) * scale).reshape(B, R, Y, H, D)
        dk_windows = torch.einsum("bryhgk,bryhgd->brykhd", dscores, grouped_q) * scale
        dv_windows = torch.einsum("bryhgk,bryhgd->brykhd", probs, grouped_dout)
        dk.index_add_(1, flat, dk_windows.reshape(B, flat.numel(), *kv_shape))
        dv.index_add_(1, flat, dv_windows.reshape(B, flat.numel(), *kv_shape))
    return dq.to(q.dtype), dk.view(k.shape).to(k.dtype), dv.view(v.shape).to(v.dtype)
