"""The ``triton`` backends of the unfused ops (``na{1,2,3}d_qk``, ``na{1,2,3}d_av``): host side of the
kernels in ``triton_kernels.py`` (imported only when a kernel runs, so this module imports without
Triton and says why it cannot run)."""

from __future__ import annotations

import math

import torch

from .._backend import Backend
from .._triton import cdiv, device_refusal, interpreter_refusal, triton_unavailable
from .reference import UnfusedWindow

DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def empty(shape, dtype: torch.dtype, device) -> torch.Tensor:
    """Every buffer these backends allocate (uninitialised: the tests NaN-fill every allocation,
    tests/surge_ops/kernel_checks.py poisoned_allocations, so an element a kernel skips shows)."""
    return torch.empty(shape, dtype=dtype, device=device)


def unit_last_dim(t: torch.Tensor) -> torch.Tensor:
    return t if t.stride(-1) == 1 else t.contiguous()


def map_strides(t: torch.Tensor) -> tuple[int, ...]:
    """(batch, head, x, y, z) strides of a ``[B, H, *spatial, C]`` tensor, the map padded to 3 axes in front."""
    rank = t.dim() - 3
    return (*t.stride()[:2], *(0,) * (3 - rank), *t.stride()[2:-1])


def geometry(t: torch.Tensor, window: UnfusedWindow) -> dict:
    """The map's sizes and dilations (padded to 3 axes) and the window's constexprs."""
    pad = 3 - len(window.kernel_size)
    sizes = (1,) * pad + tuple(t.shape[2:-1])
    kernel = (1,) * pad + window.kernel_size
    dilation = (1,) * pad + window.dilation
    causal = (False,) * pad + window.is_causal
    return dict(sizes=(*sizes, *dilation), constexprs=dict(zip(("KX", "KY", "KZ"), kernel)) | dict(
        zip(("CX", "CY", "CZ"), causal)))


def extra_strides(e: torch.Tensor) -> tuple[int, int, int]:
    return tuple(e.stride()[:3])


def queries(t: torch.Tensor) -> int:
    return math.prod(t.shape[2:-1])


def window_dot(a, r, bias, extra, window: UnfusedWindow, mask_neg_inf: bool) -> torch.Tensor:
    """``[B, H, *spatial, K + n]``: qk's forward (``a`` query, ``r`` key) or av's d attn (d out, value)."""
    from . import triton_kernels as tk

    a, r = unit_last_dim(a), unit_last_dim(r)
    B, H, D, N, n = a.shape[0], a.shape[1], a.shape[-1], queries(a), extra.shape[2]
    columns = math.prod(window.kernel_size) + n
    extra = unit_last_dim(extra) if n else a  # n = 0: never read
    out = empty((*a.shape[:-1], columns), a.dtype, a.device)
    g = geometry(a, window)
    grid = lambda meta: (cdiv(N, meta["BM"]), cdiv(columns, meta["BS"]), B * H)  # noqa: E731
    tk.window_dot[grid](
        a, r, a if bias is None else bias.contiguous(), extra, out,
        *map_strides(a), *map_strides(r), *extra_strides(extra), *g["sizes"], H, n, D,
        **g["constexprs"], HAS_BIAS=bias is not None, MASK_NEG_INF=mask_neg_inf,
    )
    return out


def window_sum(w, r, extra, window: UnfusedWindow, dtype: torch.dtype) -> torch.Tensor:
    """``[B, H, *spatial, D]``: av's forward (``w`` attn, ``r`` value) or qk's d query (d attn, key)."""
    from . import triton_kernels as tk

    w, r = w.contiguous(), unit_last_dim(r)
    B, H, D, N, n = r.shape[0], r.shape[1], r.shape[-1], queries(r), extra.shape[2]
    extra = unit_last_dim(extra) if n else r
    out = empty(r.shape, dtype, r.device)
    g = geometry(r, window)
    grid = lambda meta: (cdiv(N, meta["BM"]), cdiv(D, meta["BD"]), B * H)  # noqa: E731
    tk.window_sum[grid](
        w, r, extra, out, *map_strides(r), *extra_strides(extra), *map_strides(out), *g["sizes"], H, n, D,
        **g["constexprs"],
    )
    return out


def inverse_sum(w, a, window: UnfusedWindow, dtype: torch.dtype) -> torch.Tensor:
    """``[B, H, *spatial, D]``: qk's d key (``w`` d attn, ``a`` query) or av's d value (attn, d out)."""
    from . import triton_kernels as tk

    w, a = w.contiguous(), unit_last_dim(a)
    B, H, D, N = a.shape[0], a.shape[1], a.shape[-1], queries(a)
    n = w.shape[-1] - math.prod(window.kernel_size)
    out = empty(a.shape, dtype, a.device)
    g = geometry(a, window)
    grid = lambda meta: (cdiv(N, meta["BM"]), cdiv(D, meta["BD"]), B * H)  # noqa: E731
    tk.inverse_sum[grid](w, a, out, *map_strides(a), *map_strides(out), *g["sizes"], H, n, D, **g["constexprs"])
    return out


def extra_sum(w, a, extra: torch.Tensor) -> torch.Tensor:
    """``[B, H, n, D]`` like ``extra``: ``sum_m w[m, K + t] a[m]`` (d additional keys / values)."""
    from . import triton_kernels as tk

    w, a = w.contiguous(), unit_last_dim(a)
    B, H, D, n = a.shape[0], a.shape[1], a.shape[-1], extra.shape[2]
    out = empty(extra.shape, extra.dtype, extra.device)
    BN, BM, BD = tk.EXTRA_TILE
    sizes = (1,) * (6 - a.dim()) + tuple(a.shape[2:-1])
    tk.extra_sum[(cdiv(n, BN), cdiv(D, BD), B * H)](
        w, a, out, *map_strides(a), *extra_strides(out), *sizes, H, n, D, w.shape[-1] - n, BN=BN, BM=BM, BD=BD,
    )
    return out


# Queries one program of bias_grad sums (a multiple of its block): the partial sums stay small.
BIAS_SPAN = 1024


def bias_grad(w, rpb: torch.Tensor, window: UnfusedWindow) -> torch.Tensor:
    """``[H, 2k - 1, ...]`` like ``rpb``: the bias gradient, summed over the batch and every query."""
    from . import triton_kernels as tk

    w = w.contiguous()
    B, H, N = w.shape[0], w.shape[1], queries(w)
    n = w.shape[-1] - math.prod(window.kernel_size)
    offsets = rpb[0].numel()
    BM, BR = tk.BIAS_TILE
    blocks = cdiv(N, BIAS_SPAN)
    parts = empty((blocks, B * H, offsets), torch.float32, w.device)
    g = geometry(w, window)
    kernel = {name: g["constexprs"][name] for name in ("KX", "KY", "KZ")}
    tk.bias_grad[(blocks, cdiv(offsets, BR), B * H)](w, parts, *g["sizes"], n, BIAS_SPAN, **kernel, BM=BM, BR=BR)
    return parts.view(blocks * B, H, offsets).sum(0).view(rpb.shape).to(rpb.dtype)


# CUDA's limit on a launch grid's third axis, which holds batch * heads.
MAX_BATCH_HEADS = 65535


def refusal(t: torch.Tensor) -> str | None:
    if t.dtype not in DTYPES:
        return f"dtype {t.dtype} is not one of fp32, bf16, fp16 (the torch reference runs it)"
    if t.shape[0] * t.shape[1] > MAX_BATCH_HEADS:
        return f"batch * heads = {t.shape[0] * t.shape[1]} exceeds {MAX_BATCH_HEADS} (one grid axis of the kernels)"
    return device_refusal(t)


class TritonQK(Backend):
    """``na{1,2,3}d_qk`` on the kernels: every rank, dilation, causal axis, bias and additional key."""

    name = "triton"

    def unavailable(self) -> str | None:
        return triton_unavailable()

    def unsupported(self, query, key, rpb, extra_keys, window) -> str | None:
        return refusal(query)

    def auto_refusal(self, query, *args) -> str | None:
        return interpreter_refusal(query)

    def forward(self, query, key, rpb, extra_keys, window: UnfusedWindow):
        return window_dot(query, key, rpb if rpb.numel() else None, extra_keys, window, mask_neg_inf=True)

    def backward(self, grad_attn, query, key, rpb, extra_keys, window: UnfusedWindow):
        grad_attn = grad_attn.contiguous()
        dq = window_sum(grad_attn, key, extra_keys, window, query.dtype)
        dk = inverse_sum(grad_attn, query, window, key.dtype)
        drpb = bias_grad(grad_attn, rpb, window) if rpb.numel() else torch.zeros_like(rpb)
        d_extra = extra_sum(grad_attn, query, extra_keys) if extra_keys.shape[2] else torch.zeros_like(extra_keys)
        return dq, dk, drpb, d_extra


class TritonAV(Backend):
    """``na{1,2,3}d_av`` on the kernels: every rank, dilation, causal axis and additional value."""

    name = "triton"

    def unavailable(self) -> str | None:
        return triton_unavailable()

    def unsupported(self, attn, value, extra_values, window) -> str | None:
        return refusal(value)

    def auto_refusal(self, attn, value, *args) -> str | None:
        return interpreter_refusal(value)

    def forward(self, attn, value, extra_values, window: UnfusedWindow):
        return window_sum(attn, value, extra_values, window, value.dtype)

    def backward(self, grad_out, attn, value, extra_values, window: UnfusedWindow):
        attn = attn.contiguous()
        dattn = window_dot(grad_out, value, None, extra_values, window, mask_neg_inf=False)
        dv = inverse_sum(attn, grad_out, window, value.dtype)
        d_extra = extra_sum(attn, grad_out, extra_values) if extra_values.shape[2] else torch.zeros_like(extra_values)
        return dattn.to(attn.dtype), dv, d_extra


QK_BACKEND = TritonQK()
AV_BACKEND = TritonAV()
