"""The ``triton`` backend of ``na2d``: fused flash-style neighborhood attention (kernels in
``triton_kernels.py``; that module is imported only when a kernel runs, so this one imports
without Triton and says why it cannot run)."""

from __future__ import annotations

import math

import torch

from .._checks import Neighborhood
from .._limits import MAX_KERNEL
from .._triton import (DTYPES, HEAD_DIMS, device_refusal, dot_precision, interpreter_refusal,  # noqa: F401
                       interpreting, triton_unavailable)


def kernel_shape_refusal(head_dim: int, dtype: torch.dtype, kernel_size) -> str | None:
    if head_dim not in HEAD_DIMS:
        return f"head_dim {head_dim} is not one of {HEAD_DIMS}"
    if dtype not in DTYPES:
        return f"dtype {dtype} is not one of fp32, bf16, fp16"
    if max(kernel_size) > MAX_KERNEL:
        return f"kernel_size {tuple(kernel_size)} exceeds {MAX_KERNEL}"
    return None


def empty(shape, dtype: torch.dtype, device) -> torch.Tensor:
    """Every buffer the Triton backends allocate comes from here (tests poison it with NaN)."""
    return torch.empty(shape, dtype=dtype, device=device)


def empty_like(t: torch.Tensor) -> torch.Tensor:
    return empty(t.shape, t.dtype, t.device)


def strides(t: torch.Tensor) -> tuple[int, int, int, int]:
    """(batch, x, y, head) strides of a [B, X, Y, H, D] tensor whose last dim is contiguous."""
    return tuple(t.stride()[:4])


def unit_last_dim(t: torch.Tensor) -> torch.Tensor:
    """The kernels take any batch/x/y/head strides but read D as contiguous vectors."""
    return t if t.stride(-1) == 1 else t.contiguous()


def tile_grid(X: int, Y: int, dilation, rows: int):
    """Launch grid: every (dilation group, tile) pair on axis 0, ``rows`` (batch * heads) on axis 1."""
    dx, dy = dilation

    def grid(meta):
        tiles_x = math.ceil(math.ceil(X / dx) / meta["TX"])
        tiles_y = math.ceil(math.ceil(Y / dy) / meta["TY"])
        return (dx * tiles_x * dy * tiles_y, rows)

    return grid


def no_norm_args(q: torch.Tensor) -> tuple:
    """Placeholders for the QK-norm/RoPE arguments of the shared forward kernel (unused when NORM=False)."""
    return (q, q, q, q, q, q, 0.0)


# The TMA main loop's shared-memory ring must fit Hopper's 227 KiB a block (two stages at least).
TMA_SHARED_BYTES = 227 * 1024
TMA_BAND_KEYS = 128


def tma_refusal(q, k, v, out, nb: Neighborhood, **more) -> str | None:
    """Why the Hopper main loop (``tma_kernels.py``) cannot run this call, or None. ``more`` names the
    backward's other tensors (grad_out, dq, dk, dv), which must be TMA-compatible views too."""
    if not interpreting() and not (q.is_cuda and torch.cuda.get_device_capability(q.device)[0] >= 9):
        return "the TMA main loop needs a Hopper (sm_90) or newer GPU"
    if nb.dilation != (1, 1):
        return f"the TMA main loop runs dilation 1 only, got {nb.dilation}"
    if q.dtype == torch.float32 and dot_precision(q.dtype) != "tf32" and not interpreting():
        return "exact fp32 runs FMA dots, not the tensor cores the TMA main loop feeds"
    D = q.shape[-1]
    if 2 * 2 * TMA_BAND_KEYS * D * q.element_size() > TMA_SHARED_BYTES:
        return f"two stages of {TMA_BAND_KEYS}-key bands of head_dim {D} in {q.dtype} exceed {TMA_SHARED_BYTES} bytes"
    # torch.compile chooses the backend while tracing, where a tensor has no address: the data pointers
    # are checked when the compiled graph runs the op (a misaligned view is refused then, by name).
    traced = torch.compiler.is_compiling()
    for name, t in (("query", q), ("key", k), ("value", v), ("out", out), *more.items()):
        misaligned = not traced and t.data_ptr() % 16
        if t.stride(-1) != 1 or misaligned or any(s * t.element_size() % 16 for s in t.stride()[:-1]):
            return f"{name} is not a TMA-compatible view (16-byte aligned base and strides, unit channel stride)"
    return None


def forward(q, k, v, nb: Neighborhood, scale: float, *, out=None, norm_args=None, rope=False, main_loop="gather"):
    """(out, lse). ``norm_args`` (q/k LayerNorm parameters, RoPE tables, eps) switches on the fused
    prologue of na2d_qknorm_rope; ``out`` may be a strided view to write into. ``main_loop`` is
    ``"gather"`` (the pointer-gather kernel: any GPU, any dilation, the fused prologue) or ``"tma"``
    (the Hopper main loop, where ``tma_refusal`` allows it: the ``triton-tma`` backend)."""
    q, k, v = unit_last_dim(q), unit_last_dim(k), unit_last_dim(v)
    B, X, Y, H, D = q.shape
    out = empty_like(q) if out is None else out
    lse = empty((B, X, Y, H), torch.float32, q.device)
    if main_loop == "tma":
        reason = "the fused prologue runs in the gather kernel only" if norm_args is not None else tma_refusal(q, k, v, out, nb)
        if reason is not None:
            raise ValueError(f"main_loop='tma': {reason}")
        _forward_tma(q, k, v, out, lse, nb, scale)
        return out, lse
    if main_loop != "gather":
        raise ValueError(f"main_loop must be 'tma', 'gather' or None, got {main_loop!r}")
    from . import triton_kernels as tk

    (kx, ky), dilation, (cx, cy) = nb
    tk.na2d_fwd[tile_grid(X, Y, dilation, B * H)](
        q, k, v, out, lse,
        *strides(q), *strides(k), *strides(v), *strides(out),
        X, Y, H, H // k.shape[3], *dilation, scale * tk.LOG2E,
        *(norm_args if norm_args is not None else no_norm_args(q)),
        D=D, KX=kx, KY=ky, CX=cx, CY=cy, NORM=norm_args is not None, ROPE=rope,
        PRECISION=dot_precision(q.dtype),
    )
    return out, lse


def descriptors(*tensors):
    """Host tensor descriptors of [B, X, Y, H, D] tensors; each kernel config's pre-hook sets their
    boxes, so the one given here is a placeholder."""
    from triton.tools.tensor_descriptor import TensorDescriptor

    return [TensorDescriptor(t, list(t.shape), list(t.stride()), [1, 1, 1, 1, t.shape[-1]]) for t in tensors]


def tma_grid(tiles_of, rows: int):
    """One program per (row, tile x, tile y), rows = batch * heads (query heads or key/value heads)."""
    X, Y = tiles_of
    return lambda meta: (rows * math.ceil(X / meta["TX"]) * math.ceil(Y / meta["TY"]),)


def _forward_tma(q, k, v, out, lse, nb: Neighborhood, scale: float) -> None:
    from . import tma_kernels as tk

    B, X, Y, H, D = q.shape
    descs = descriptors(q, k, v, out)
    (kx, ky), _, (cx, cy) = nb

    tiles = tma_grid((X, Y), B * H)

    def grid(meta):
        count = tiles(meta)[0]
        return (min(count, tk.PROGRAMS_PER_SM * multiprocessors(q.device)) if meta["PERSISTENT"] else count,)

    tk.na2d_fwd_tma[grid](
        *descs, lse, X, Y, H, H // k.shape[3], scale * tk.LOG2E, B * H,
        D=D, KX=kx, KY=ky, CX=cx, CY=cy, PRECISION=dot_precision(q.dtype),
    )


def multiprocessors(device) -> int:
    return torch.cuda.get_device_properties(device).multi_processor_count if device.type == "cuda" else 1


def backward(grad_out, q, k, v, out, lse, nb: Neighborhood, scale: float, *, grads=None, main_loop="gather"):
    """(dq, dk, dv). ``grads`` may supply the three output tensors (any strides, any float dtype);
    ``main_loop`` as for ``forward``."""
    q, k, v = unit_last_dim(q), unit_last_dim(k), unit_last_dim(v)
    out = out.contiguous()
    grad_out = grad_out.contiguous()
    lse = lse.contiguous()
    B, X, Y, H, D = q.shape
    H_kv = k.shape[3]
    dq, dk, dv = grads if grads is not None else (empty_like(q), empty_like(k), empty_like(v))
    delta = empty_like(lse)
    tensors = dict(grad_out=grad_out, dq=dq, dk=dk, dv=dv)
    if main_loop == "tma":
        reason = tma_refusal(q, k, v, out, nb, **tensors)
        if reason is not None:
            raise ValueError(f"main_loop='tma': {reason}")
        _backward_tma(q, k, v, out, grad_out, lse, delta, dq, dk, dv, nb, scale)
        return dq, dk, dv
    if main_loop != "gather":
        raise ValueError(f"main_loop must be 'tma', 'gather' or None, got {main_loop!r}")
    from . import triton_kernels as tk

    (kx, ky), dilation, (cx, cy) = nb
    common = dict(D=D, KX=kx, KY=ky, CX=cx, CY=cy, PRECISION=dot_precision(q.dtype))
    tk.na2d_bwd_dq[tile_grid(X, Y, dilation, B * H)](
        q, k, v, out, grad_out, dq, lse, delta,
        *strides(q), *strides(k), *strides(v), *strides(out), *strides(dq),
        X, Y, H, H // H_kv, *dilation, scale * tk.LOG2E, scale, **common,
    )
    tk.na2d_bwd_dkdv[tile_grid(X, Y, dilation, B * H_kv)](
        q, k, v, grad_out, dk, dv, lse, delta,
        *strides(q), *strides(k), *strides(v), *strides(grad_out), *strides(dk), *strides(dv),
        X, Y, H, H // H_kv, *dilation, scale * tk.LOG2E, scale, **common,
    )
    return dq, dk, dv


def _backward_tma(q, k, v, out, grad_out, lse, delta, dq, dk, dv, nb: Neighborhood, scale: float) -> None:
    from . import tma_kernels as tk

    B, X, Y, H, D = q.shape
    H_kv = k.shape[3]
    (kx, ky), _, (cx, cy) = nb
    common = dict(D=D, KX=kx, KY=ky, CX=cx, CY=cy, PRECISION=dot_precision(q.dtype))
    tk.na2d_bwd_dq_tma[tma_grid((X, Y), B * H)](
        *descriptors(q, k, v, out, grad_out, dq), lse, delta, X, Y, H, H // H_kv, scale * tk.LOG2E, scale, **common,
    )
    tk.na2d_bwd_dkdv_tma[tma_grid((X, Y), B * H_kv)](
        *descriptors(q, k, v, grad_out, dk, dv), lse, delta, X, Y, H, H // H_kv, scale * tk.LOG2E, scale, **common,
    )


class TritonBackend:
    name = "triton"

    def unavailable(self) -> str | None:
        return triton_unavailable()

    def unsupported(self, q, k, v, nb: Neighborhood, scale) -> str | None:
        return device_refusal(q) or kernel_shape_refusal(q.shape[-1], q.dtype, nb.kernel_size)

    def auto_refusal(self, q, *args) -> str | None:
        return interpreter_refusal(q)

    def forward(self, q, k, v, nb: Neighborhood, scale: float):
        return forward(q, k, v, nb, scale)

    def backward(self, grad_out, q, k, v, out, lse, nb: Neighborhood, scale: float):
        return backward(grad_out, q, k, v, out, lse, nb, scale)


BACKEND = TritonBackend()
