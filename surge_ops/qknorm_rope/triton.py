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
per-program partial parameter gradients that a last small kernel sums into the four gradients.
Each row kernel takes q and k in one launch (program axis 1), and the backward's programs loop over
several row blocks, so that its partial sums stay few (:data:`ROW_PROGRAMS`): a backward makes
three launches beside the na2d kernels' (it made six, four of them torch sums; at 512^2 of 8x more partials).
"""

from __future__ import annotations

import functools

import torch

from .._backend import Backend
from .._checks import Neighborhood
from ..na2d import triton as na2d_triton
from .rope import band_frequencies, neighborhood_temperature

ROWS_PER_BLOCK = 32
# the backward row kernel's programs for q (and as many for k) at most: each loops over enough row
# blocks to stay within it, and writes one partial sum per LayerNorm parameter
ROW_PROGRAMS = 1024
PARTIAL_ROWS_PER_STEP = 64  # rows of partial sums the sum kernel adds per step (a power of 2)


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
        q_n, k_n = _normalise_rows(q, k, norm_params, (sin, cos), eps, rope)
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


def _normalise_rows(q_view, k_view, norm_params, tables, eps, rope):
    """(RoPE(LayerNorm_q(q)), RoPE(LayerNorm_k(k))), each a contiguous [B, X, Y, H, D] tensor of
    q's dtype (one launch)."""
    from ..na2d import triton_kernels as tk

    B, X, Y, H, D = q_view.shape
    normalised = na2d_triton.empty((2, *q_view.shape), q_view.dtype, q_view.device)
    rows = B * X * Y * H
    tk.norm_rope_rows[(_blocks(rows), 2)](
        q_view, normalised, *norm_params, *tables, eps, X, Y, H, rows, q_view.stride(2), _k_offset(q_view, k_view),
        D=D, ROPE=rope, BLOCK_R=ROWS_PER_BLOCK,
    )
    return normalised.unbind(0)


def _k_offset(q_view, k_view) -> int:
    """Elements from q's first to k's first, in the packed tensor both view (the row kernels take
    q's pointer and this offset)."""
    assert q_view.stride() == k_view.stride() and q_view.dtype == k_view.dtype
    return (k_view.data_ptr() - q_view.data_ptr()) // q_view.element_size()


def _norm_rope_backward(q_view, k_view, grads, dq_view, dk_view, norm_params, tables, eps, rope):
    """Writes d q into ``dq_view`` and d k into ``dk_view`` (``grads``: [2, B, X, Y, H, D], the
    gradients of the normalised, rotated q and k); returns the four LayerNorm parameter gradients,
    each in its parameter's dtype."""
    from ..na2d import triton_kernels as tk

    B, X, Y, H, D = q_view.shape
    rows = B * X * Y * H
    blocks = _blocks(rows)
    blocks_per_program = max(1, -(-blocks // ROW_PROGRAMS))
    programs = -(-blocks // blocks_per_program)
    partials = na2d_triton.empty((programs, 4, D), torch.float32, q_view.device)
    q_weight, _, k_weight, _ = norm_params
    k_offset = _k_offset(q_view, k_view)  # the kernel finds dk from dq's pointer the same way
    assert _k_offset(dq_view, dk_view) == k_offset and dq_view.stride() == q_view.stride()
    tk.norm_rope_rows_bwd[(programs, 2)](
        q_view, grads, dq_view, q_weight, k_weight, *tables, partials, eps, X, Y, H, rows, q_view.stride(2),
        k_offset, blocks_per_program, D=D, ROPE=rope, BLOCK_R=ROWS_PER_BLOCK,
    )
    param_grads = [na2d_triton.empty(p.shape, p.dtype, p.device) for p in norm_params]
    tk.sum_partials[(4,)](partials, *param_grads, programs, D=D, BLOCK_P=PARTIAL_ROWS_PER_STEP)
    return param_grads


def _normalised_grad_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype of the gradients of the normalised, rotated q and k between the na2d backward and
    the LayerNorm backward: bf16 for bf16 (what a chain of torch ops would hand on, and half the
    bytes of the largest tensors the row kernel reads; the CPU tests' errors move from 5.0e-3 to
    5.2e-3), fp32 otherwise (fp16's range: d of the normalised q is d q times q's spread, which can
    pass 65504 where d q does not)."""
    return torch.bfloat16 if dtype == torch.bfloat16 else torch.float32


def backward(grad_out, qkv, norm_params, out, lse, heads: int, nb: Neighborhood, eps: float, rope: bool, scale: float,
             main_loop="gather", normalised=None):
    """(d qkv, d norm_params...); ``normalised``: forward(keep=True)'s (q, k) of this very qkv, if kept."""
    qkv = qkv.contiguous()
    B, X, Y, C = qkv.shape
    D = C // (3 * heads)
    q, k, v = split_heads(qkv, heads)
    tables = rope_tables(X, Y, D, nb, qkv.device)
    if normalised is None:
        normalised = _normalise_rows(q, k, norm_params, tables, eps, rope)
    q_n, k_n = normalised

    dqkv = na2d_triton.empty_like(qkv)
    dq_view, dk_view, dv_view = split_heads(dqkv, heads)
    dq_n, dk_n = d_normalised = na2d_triton.empty((2, *q.shape), _normalised_grad_dtype(qkv.dtype), qkv.device)
    shape5 = (B, X, Y, heads, D)
    na2d_triton.backward(
        grad_out.reshape(shape5), q_n, k_n, v, out.reshape(shape5), lse, nb, scale, grads=(dq_n, dk_n, dv_view),
        main_loop=main_loop,
    )
    return (dqkv, *_norm_rope_backward(q, k, d_normalised, dq_view, dk_view, norm_params, tables, eps, rope))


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
