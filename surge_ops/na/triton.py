"""The ``triton`` backend of the general neighborhood attention (``triton_kernels.py``): rank 1, 2 or 3,
stride, dilation, causal axes, additional keys/values, forward and backward. The plain 2-D case
(stride 1, no additional tokens) stays on ``na2d``'s own kernels (``na2d/triton.py``).

The kernels take the window rule as tables (``axis_tables``) built here from the reference's
``window_starts`` / ``axis_window``, so the two cannot disagree on a window."""

from __future__ import annotations

import functools
import math

import torch

from .._backend import Backend
from .._checks import Window
from .._triton import DTYPES, HEAD_DIMS, cdiv, device_refusal, dot_precision, interpreter_refusal, triton_unavailable
from .reference import axis_window, window_starts

# Queries an additional-key dk/dv program sums over (its split of the map): enough splits to fill a
# GPU on one (batch, head), few enough partial sums for the host to add.
EXTRA_QUERIES_PER_SPLIT = 4096


def empty(shape, dtype: torch.dtype, device) -> torch.Tensor:
    """Every buffer this backend allocates (uninitialised: the tests NaN-fill every allocation,
    tests/surge_ops/kernel_checks.py poisoned_allocations, so an element a kernel skips shows)."""
    return torch.empty(shape, dtype=dtype, device=device)


def axis_tables(length: int, kernel: int, stride: int, dilation: int, causal: bool) -> torch.Tensor:
    """[3, length] int32 of one axis, in dilation-group coordinates: each query's window start, and for
    each key the first and last query whose window holds it. A key no window holds gets the first
    query of the next key that is held and the last query of the previous one, so both rows stay
    non-decreasing and a tile's range of queries is still a superset of the right one."""
    group, in_group, start = window_starts(length, kernel, dilation, causal, stride=stride)
    index, valid = axis_window(length, kernel, dilation, causal, stride=stride)
    seen = torch.zeros(length, length, dtype=torch.bool)
    seen[torch.arange(length)[:, None].expand_as(index)[valid], index[valid]] = True
    queries = in_group[:, None].expand(length, length)
    first = torch.where(seen, queries, length).amin(0)
    last = torch.where(seen, queries, -1).amax(0)
    for g in range(min(dilation, length)):  # the fill runs along each dilation group's own keys
        first[g::dilation] = first[g::dilation].flip(0).cummin(0).values.flip(0)
        last[g::dilation] = last[g::dilation].cummax(0).values
    group_length = (length - group + dilation - 1) // dilation
    first, last = first.clamp(max=group_length - 1), last.clamp(min=0)
    return torch.stack([start, first, last]).to(torch.int32)


@functools.lru_cache(maxsize=64)
def tables(spatial: tuple[int, int, int], window: Window, device: torch.device) -> torch.Tensor:
    """[3 kinds, 3 axes, max length] int32 on ``device``: ``axis_tables`` of the three axes of a map
    padded to rank 3 (cached: a shape's tables never change)."""
    lmax = max(spatial)
    out = torch.zeros(3, 3, lmax, dtype=torch.int32)
    for axis, (length, *rule) in enumerate(zip(spatial, *window)):
        kernel, stride, dilation, causal = rule
        out[:, axis, :length] = axis_tables(length, kernel, stride, dilation, causal)
    return out.to(device)


def as_rank3(window: Window) -> Window:
    """The window padded to rank 3 the way ``as_map3`` pads the map: unit axes with kernel 1."""
    rank = len(window.kernel_size)

    def padded(values, unit):
        return {1: (unit, unit, *values), 2: (*values, unit), 3: tuple(values)}[rank]

    return Window(padded(window.kernel_size, 1), padded(window.stride, 1), padded(window.dilation, 1),
                  padded(window.is_causal, False))


def as_map3(t: torch.Tensor) -> torch.Tensor:
    """[B, *spatial, H, D] as [B, X, Y, Z, H, D] (rank 1 as [B, 1, 1, L, ...], rank 2 as [B, X, Y, 1, ...])."""
    rank = t.dim() - 3
    if rank == 1:
        return t[:, None, None]
    if rank == 2:
        return t.unsqueeze(3)
    return t


def unit_last_dim(t: torch.Tensor) -> torch.Tensor:
    return t if t.stride(-1) == 1 else t.contiguous()


def map_strides(t: torch.Tensor) -> tuple:
    """(batch, x, y, z, head) strides of a [B, X, Y, Z, H, D] tensor."""
    return tuple(t.stride()[:5])


def token_strides(t: torch.Tensor) -> tuple:
    """(batch, token, head) strides of an additional-token tensor [B, n, H, D]."""
    return tuple(t.stride()[:3])


def grid(spatial3, dilation3, rows: int):
    def launch(meta):
        tiles = 1
        for length, d, t in zip(spatial3, dilation3, (meta["TX"], meta["TY"], meta["TZ"])):
            tiles *= d * math.ceil(math.ceil(length / d) / t)
        return (tiles, rows)

    return launch


def _extras(q, extra_keys, extra_values):
    if extra_keys is None or extra_keys.shape[1] == 0:
        placeholder = q.new_empty(q.shape[0], 0, 1, q.shape[-1])
        return placeholder, placeholder, 0
    return unit_last_dim(extra_keys), unit_last_dim(extra_values), extra_keys.shape[1]


def forward(q, k, v, window: Window, scale: float, extra_keys=None, extra_values=None):
    """(out, lse) of the general case, any rank."""
    from . import triton_kernels as tk

    rank = q.dim() - 3
    q, k, v = (unit_last_dim(t) for t in (q, k, v))
    ek, ev, n_extra = _extras(q, extra_keys, extra_values)
    q3, k3, v3 = as_map3(q), as_map3(k), as_map3(v)
    B, X, Y, Z, H, D = q3.shape
    w3 = as_rank3(window)
    out = empty(q.shape, q.dtype, q.device)
    lse = empty(q.shape[:-1], torch.float32, q.device)
    table = tables((X, Y, Z), w3, q.device)
    (kx, ky, kz), _, dilation, (cx, cy, cz) = w3
    tk.FORWARD[rank][grid((X, Y, Z), dilation, B * H)](
        q3, k3, v3, ek, ev, as_map3(out), lse, table, table.shape[-1],
        *map_strides(q3), *map_strides(k3), *map_strides(v3), *map_strides(as_map3(out)),
        *token_strides(ek), *token_strides(ev),
        X, Y, Z, H, H // k3.shape[4], *dilation, n_extra, scale * tk.LOG2E,
        D=D, KX=kx, KY=ky, KZ=kz, CX=cx, CY=cy, CZ=cz, PRECISION=dot_precision(q.dtype),
    )
    return out, lse


def backward(grad_out, q, k, v, out, lse, window: Window, scale: float, extra_keys=None, extra_values=None):
    """(dq, dk, dv, d extra_keys, d extra_values) of the general case; the last two only where
    additional tokens were given (None otherwise)."""
    from . import triton_kernels as tk

    rank = q.dim() - 3
    q, k, v = (unit_last_dim(t) for t in (q, k, v))
    out, grad_out, lse = out.contiguous(), grad_out.contiguous(), lse.contiguous()
    ek, ev, n_extra = _extras(q, extra_keys, extra_values)
    q3, k3, v3, o3, g3 = (as_map3(t) for t in (q, k, v, out, grad_out))
    B, X, Y, Z, H, D = q3.shape
    H_kv = k3.shape[4]
    w3 = as_rank3(window)
    table = tables((X, Y, Z), w3, q.device)
    (kx, ky, kz), _, dilation, (cx, cy, cz) = w3
    dq, dk, dv = (empty(t.shape, t.dtype, t.device) for t in (q, k, v))
    delta = empty(lse.shape, torch.float32, q.device)
    common = dict(D=D, KX=kx, KY=ky, KZ=kz, CX=cx, CY=cy, CZ=cz, PRECISION=dot_precision(q.dtype))
    tk.BACKWARD_DQ[rank][grid((X, Y, Z), dilation, B * H)](
        q3, k3, v3, ek, ev, o3, g3, as_map3(dq), lse, delta, table, table.shape[-1],
        *map_strides(q3), *map_strides(k3), *map_strides(v3), *map_strides(o3), *map_strides(as_map3(dq)),
        *token_strides(ek), *token_strides(ev),
        X, Y, Z, H, H // H_kv, *dilation, n_extra, scale * tk.LOG2E, scale, **common,
    )
    tk.BACKWARD_DKDV[rank][grid((X, Y, Z), dilation, B * H_kv)](
        q3, k3, v3, g3, as_map3(dk), as_map3(dv), lse, delta, table, table.shape[-1],
        *map_strides(q3), *map_strides(k3), *map_strides(v3), *map_strides(g3),
        *map_strides(as_map3(dk)), *map_strides(as_map3(dv)),
        X, Y, Z, H, H // H_kv, *dilation, scale * tk.LOG2E, scale, **common,
    )
    if extra_keys is None:
        return dq, dk, dv, None, None
    if n_extra == 0:
        return dq, dk, dv, torch.zeros_like(extra_keys), torch.zeros_like(extra_values)
    block_e, block_m, warps, stages = tk.EXTRA_TILE
    splits = cdiv(X * Y * Z, EXTRA_QUERIES_PER_SPLIT)
    parts = empty((2, splits, B, n_extra, H_kv, D), torch.float32, q.device)
    tk.backward_extra[(B * H_kv, cdiv(n_extra, block_e), splits)](
        q3, ek, ev, g3, lse, delta, parts[0], parts[1],
        *map_strides(q3), *map_strides(g3), *token_strides(ek), *token_strides(ev),
        X, Y, Z, H, H // H_kv, n_extra, B, EXTRA_QUERIES_PER_SPLIT, scale * tk.LOG2E,
        D=D, PRECISION=dot_precision(q.dtype), BLOCK_E=block_e, BLOCK_M=block_m, num_warps=warps, num_stages=stages,
    )
    d_extra_keys, d_extra_values = parts.sum(1)  # a fixed order: the same sums on every run
    return dq, dk, dv, (d_extra_keys * scale).to(extra_keys.dtype), d_extra_values.to(extra_values.dtype)


def shape_refusal(q, v) -> str | None:
    head_dim = q.shape[-1]
    if v.shape[-1] != head_dim:
        return (f"the Triton kernels need value's head_dim to be key's ({head_dim}), got {v.shape[-1]}; "
                "the torch reference and natten take it")
    if head_dim not in HEAD_DIMS:
        return f"head_dim {head_dim} is not one of {HEAD_DIMS}"
    if q.dtype not in DTYPES:
        return f"dtype {q.dtype} is not one of fp32, bf16, fp16"
    return None


class TritonBackend(Backend):
    """The general kernels; calls reach it through the rank's dispatcher (``na/op.py``)."""

    name = "triton"

    def unavailable(self) -> str | None:
        return triton_unavailable()

    def unsupported(self, q, k, v, nb, scale, extra_keys=None, extra_values=None) -> str | None:
        return device_refusal(q) or shape_refusal(q, v)

    def auto_refusal(self, q, *args) -> str | None:
        return interpreter_refusal(q)

    def forward(self, q, k, v, nb, scale: float, extra_keys=None, extra_values=None):
        return forward(q, k, v, Window.of(nb), scale, extra_keys, extra_values)

    def backward(self, grad_out, q, k, v, out, lse, nb, scale: float, extra_keys=None, extra_values=None):
        grads = backward(grad_out, q, k, v, out, lse, Window.of(nb), scale, extra_keys, extra_values)
        return grads if extra_keys is not None else grads[:3]


BACKEND = TritonBackend()
