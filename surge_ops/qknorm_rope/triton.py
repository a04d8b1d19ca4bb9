"""The ``triton`` backend of ``na2d_qknorm_rope``.

Forward (``main_loop="gather"``, the default): one kernel (the na2d forward kernel with its QK-norm
prologue switched on) reads q, k and v straight out of the packed ``qkv`` through strided views,
applies LayerNorm and RoPE to the query tile and to every key chunk of the halo as it is loaded, and
attends. ``main_loop="tma"`` (Hopper): a row kernel materialises the normalised, rotated q and k, then
the na2d forward's TMA main loop attends over them and v (more bytes, faster dots); its backward
runs the TMA backward kernels.

Backward: the normalised, rotated q and k are materialised once by a small row kernel, the na2d
backward kernels run on them (dv lands directly in the packed dqkv), and a second row kernel
rotates dq and dk back (by -angle) and back-propagates through LayerNorm, writing dqkv and
per-block partial parameter gradients that torch sums.
"""

from __future__ import annotations

import functools

import torch

from .._backend import Backend
from .._checks import Neighborhood
from ..na2d import triton as na2d_triton
from .rope import band_frequencies, neighborhood_temperature

ROWS_PER_BLOCK = 32


@functools.lru_cache(maxsize=32)
def rope_tables(X: int, Y: int, head_dim: int, nb: Neighborhood, device: torch.device):
    """(sin, cos) [X + Y, D/4] fp32: row angles then column angles, the same fp32 products as
    ``rope.rope_tables`` (which expands them to [X, Y, D]). Cached: they depend on the shape only,
    and building them is several small launches per call."""
    freqs = band_frequencies(head_dim, neighborhood_temperature(nb.kernel_size, nb.dilation), device)
    positions = torch.cat([torch.arange(X, device=device, dtype=torch.float32),
                           torch.arange(Y, device=device, dtype=torch.float32)])
    angles = positions[:, None] * freqs
    return angles.sin().contiguous(), angles.cos().contiguous()


def split_heads(qkv: torch.Tensor, heads: int):
    """Strided q, k, v views [B, X, Y, heads, D] of the packed, contiguous qkv (no copies)."""
    B, X, Y, C = qkv.shape
    return qkv.view(B, X, Y, 3, heads, C // (3 * heads)).unbind(3)


def forward(qkv, norm_params, heads: int, nb: Neighborhood, eps: float, rope: bool, scale: float, main_loop="gather",
            keep: bool = False):
    """(out, lse); with ``keep``, (out, lse, normalised): the TMA main loop's normalised, rotated
    (q, k), which ``backward`` then takes instead of recomputing them (None for the gather kernel,
    which normalises on chip)."""
    qkv = qkv.contiguous()
    B, X, Y, C = qkv.shape
    D = C // (3 * heads)
    q, k, v = split_heads(qkv, heads)
    sin, cos = rope_tables(X, Y, D, nb, qkv.device)
    out = na2d_triton.empty((B, X, Y, heads * D), qkv.dtype, qkv.device)
    out_heads = out.view(B, X, Y, heads, D)
    if main_loop == "tma":
        q_weight, q_bias, k_weight, k_bias = norm_params
        q_n = _normalise_rows(q, q_weight, q_bias, (sin, cos), eps, rope)
        k_n = _normalise_rows(k, k_weight, k_bias, (sin, cos), eps, rope)
        _, lse = na2d_triton.forward(q_n, k_n, v, nb, scale, out=out_heads, main_loop="tma")
        return (out, lse, (q_n, k_n)) if keep else (out, lse)
    if main_loop != "gather":
        raise ValueError(f"main_loop must be 'gather' or 'tma', got {main_loop!r}")
    _, lse = na2d_triton.forward(
        q, k, v, nb, scale, out=out_heads, norm_args=(*norm_params, sin, cos, eps), rope=rope, main_loop="gather"
    )
    return (out, lse, None) if keep else (out, lse)


def _blocks(rows: int) -> int:
    return -(-rows // ROWS_PER_BLOCK)


def _normalise_rows(x_view, weight, bias, tables, eps, rope):
    """RoPE(LayerNorm(x)) materialised as a contiguous [B, X, Y, H, D] tensor of x's dtype."""
    from ..na2d import triton_kernels as tk

    B, X, Y, H, D = x_view.shape
    dst = na2d_triton.empty(x_view.shape, x_view.dtype, x_view.device)
    rows = B * X * Y * H
    tk.norm_rope_rows[(_blocks(rows),)](
        x_view, dst, weight, bias, *tables, eps, X, Y, H, rows, x_view.stride(2), H * D,
        D=D, ROPE=rope, BLOCK_R=ROWS_PER_BLOCK,
    )
    return dst


def _norm_rope_backward(x_view, grad, dx_view, weight, tables, eps, rope):
    """Writes d x into ``dx_view``; returns (d weight, d bias) in fp32."""
    from ..na2d import triton_kernels as tk

    B, X, Y, H, D = x_view.shape
    rows = B * X * Y * H
    blocks = _blocks(rows)
    partials = na2d_triton.empty((2, blocks, D), torch.float32, x_view.device)
    tk.norm_rope_rows_bwd[(blocks,)](
        x_view, grad, dx_view, weight, *tables, partials[0], partials[1], eps, X, Y, H, rows, x_view.stride(2),
        D=D, ROPE=rope, BLOCK_R=ROWS_PER_BLOCK,
    )
    return partials[0].sum(0), partials[1].sum(0)


def backward(grad_out, qkv, norm_params, out, lse, heads: int, nb: Neighborhood, eps: float, rope: bool, scale: float,
             main_loop="gather", normalised=None):
    """(d qkv, d norm_params...); ``normalised``: forward(keep=True)'s (q, k) of this very qkv, if kept."""
    qkv = qkv.contiguous()
    B, X, Y, C = qkv.shape
    D = C // (3 * heads)
    q, k, v = split_heads(qkv, heads)
    q_weight, q_bias, k_weight, k_bias = norm_params
    tables = rope_tables(X, Y, D, nb, qkv.device)
    if normalised is None:
        normalised = (_normalise_rows(q, q_weight, q_bias, tables, eps, rope),
                      _normalise_rows(k, k_weight, k_bias, tables, eps, rope))
    q_n, k_n = normalised

    dqkv = na2d_triton.empty_like(qkv)
    dq_view, dk_view, dv_view = split_heads(dqkv, heads)
    dq_n = na2d_triton.empty(q.shape, torch.float32, qkv.device)
    dk_n = na2d_triton.empty_like(dq_n)
    shape5 = (B, X, Y, heads, D)
    na2d_triton.backward(
        grad_out.reshape(shape5), q_n, k_n, v, out.reshape(shape5), lse, nb, scale, grads=(dq_n, dk_n, dv_view),
        main_loop=main_loop,
    )
    dq_weight, dq_bias = _norm_rope_backward(q, dq_n, dq_view, q_weight, tables, eps, rope)
    dk_weight, dk_bias = _norm_rope_backward(k, dk_n, dk_view, k_weight, tables, eps, rope)
    grads = (dq_weight, dq_bias, dk_weight, dk_bias)
    return (dqkv, *(g.to(p.dtype) for g, p in zip(grads, norm_params)))


class TritonBackend(Backend):
    """``main_loop`` picks the kernels (module docstring): ``"gather"`` is the ``triton`` backend,
    ``"tma"`` the ``triton-tma`` one (``triton_tma.py``)."""

    def __init__(self, main_loop: str = "gather"):
        self.main_loop = main_loop
        self.name = "triton" if main_loop == "gather" else f"triton-{main_loop}"

    def unavailable(self) -> str | None:
        return na2d_triton.triton_unavailable()

    def unsupported(self, qkv, norm_params, heads, nb: Neighborhood, eps, rope, scale) -> str | None:
        head_dim = qkv.shape[-1] // (3 * heads)
        return na2d_triton.device_refusal(qkv) or na2d_triton.kernel_shape_refusal(head_dim, qkv.dtype, nb.kernel_size)

    def auto_refusal(self, qkv, *args) -> str | None:
        return na2d_triton.interpreter_refusal(qkv)

    def forward(self, qkv, norm_params, heads, nb, eps, rope, scale):
        return forward(qkv, norm_params, heads, nb, eps, rope, scale, self.main_loop)

    def rerun(self, qkv, norm_params, heads, nb, eps, rope, scale):
        """The forward of a backward that follows at once (``nad_block``'s recomputing backward):
        (out, lse, saved), ``saved`` for ``backward(..., saved=saved)`` (the TMA main loop's normalised
        q and k: two row passes the backward does not repeat)."""
        return forward(qkv, norm_params, heads, nb, eps, rope, scale, self.main_loop, keep=True)

    def backward(self, grad_out, qkv, norm_params, out, lse, heads, nb, eps, rope, scale, saved=None):
        return backward(grad_out, qkv, norm_params, out, lse, heads, nb, eps, rope, scale, self.main_loop,
                        normalised=saved)


BACKEND = TritonBackend()
