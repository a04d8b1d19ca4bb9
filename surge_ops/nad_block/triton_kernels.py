"""The Triton forward of ``nad_block``: a whole NAD block in two kernels.

``nad_block_kv`` writes every token's normalised, rotated k and v once (2C a token). Then each
program of ``nad_block_fwd`` owns one ``TX x TY`` query tile of one dilation group of one image (the
tiling and the halo of ``na2d.triton_kernels``), and for each head it

* projects the tile's tokens to q (``x @ Wq_h^T``), LayerNorms and rotates them;
* walks the tile's key halo in chunks of ``BLOCK_N`` tokens, reading their k and v, and runs the
  online softmax;
* multiplies the head's attention output into the proj accumulator (``a_h @ Wproj[:, h]^T``).

Then ``y = x + proj(a)`` and the MLP, its 4C hidden walked in ``BLOCK_H`` slices as in the block
tail kernel, and ``out = y + mlp(y)`` is written once.

Version 1 recomputed the halo's k and v from x inside the block kernel (x read once, the output
written once): by the count it should have won where the block is memory-bound, and it lost at every
stage it ran (0.42-0.51 ms against 0.16-0.27 at 512^2 x 64 ... 128^2 x 256 on an H100, 2026-12-21/22:
the projection of the 16 x 16 halo four times over was the cost, docs/kernels.md); it is gone.
``python benchmarks/roofline.py --fused-block`` still prints that ideal kernel's count per stage: it
is the block's floor.
"""

from __future__ import annotations

import triton
import triton.language as tl

from .._launch import cached_launch
from .._triton_math import INTERPRET, dot, to_dtype
from ..na2d.tma_kernels import _band_visible, halo_width, band_rows
from ..na2d.triton_kernels import _attend_chunk, _halo_chunk, _in_window, _norm_rope, _query_tile, _window_start
from ..proj_residual_mlp.triton_kernels import TL_DTYPES, _plus_mlp, dtype_arguments  # noqa: F401

# (TX, TY, BLOCK_N, BLOCK_H, num_warps, num_stages). The query tile is 8 x 8 or 8 x 16 tokens: the
# halo a tile recomputes grows as (T + k - 1)^2 / T^2 for small tiles and the wasted (masked) products
# of its attention as (T + k - 1)^2 / k^2 for large ones; 8 x 8 minimises their sum at k = 9.
TILES = [(8, 8, 64, 32, 4, 2), (8, 8, 64, 64, 8, 2), (8, 8, 32, 32, 4, 2), (8, 8, 64, 32, 8, 3),
         (8, 16, 64, 32, 8, 2)]
# Two [tile, C] fp32 accumulators (proj, then the MLP) live in registers: keep tile * C within 64 KiB.
MAX_ACCUMULATOR = 128 * 128


# The key/value bands the TMA form (KV_TMA) fetches: about this many keys, whole rows of the halo.
TMA_BAND = 128
_TMA_BAND = tl.constexpr(TMA_BAND)  # the same, readable inside a kernel


def _config(tile) -> triton.Config:
    tx, ty, block_n, block_h, warps, stages = tile
    return triton.Config({"TX": tx, "TY": ty, "BLOCK_N": block_n, "BLOCK_H": block_h}, num_warps=warps,
                         num_stages=stages, pre_hook=_set_kv_box)


def _set_kv_box(nargs) -> None:
    """With KV_TMA, the key/value descriptor's box is one band of this config's halo."""
    if nargs.get("KV_TMA"):
        ty, ky, d = nargs["TY"], nargs["KY"], nargs["C"] // nargs["HEADS"]
        nargs["KV_DESC"].block_shape = [1, band_rows(TMA_BAND, ty, ky), halo_width(ty, ky), 1, d]


def _configs() -> list[triton.Config]:
    if INTERPRET:  # one small tile keeps CPU tests quick and exercises every tile and slice mask
        return [_config((4, 8, 16, 16, 1, 1))]
    return gpu_configs()


def gpu_configs(C: int | None = None, hidden: int | None = None) -> list[triton.Config]:
    """The kernel's autotuning space on a GPU; with the widths, pruned as the GPU prunes it for them
    (the bounds-checked CPU tests run each of these)."""
    space = [_config(tile) for tile in TILES]
    return space if C is None else _prune(space, {}, C=C, HIDDEN=hidden)


def _prune(configs, named_args, **kwargs):
    C, hidden = kwargs.get("C", named_args.get("C")), kwargs.get("HIDDEN", named_args.get("HIDDEN"))
    fits = [c for c in configs if hidden % c.kwargs["BLOCK_H"] == 0
            and c.kwargs["TX"] * c.kwargs["TY"] * C <= MAX_ACCUMULATOR]
    return fits or [min(configs, key=lambda c: c.kwargs["TX"] * c.kwargs["TY"] * c.kwargs["BLOCK_H"])]


@triton.jit
def _tokens(base, px, py, valid, stride_x, stride_y, C: tl.constexpr):
    """The [R, C] rows of x at map positions (px, py); zero where not valid."""
    c = tl.arange(0, C)
    return tl.load(base + (px * stride_x + py * stride_y)[:, None] + c[None, :], mask=valid[:, None], other=0.0)


@triton.jit
def _head_weight(W, row0, C: tl.constexpr, D: tl.constexpr, COMPUTE: tl.constexpr):
    """W[row0 : row0 + D, :].T as a [C, D] operand: one head's slice of the qkv Linear."""
    c = tl.arange(0, C)
    d = tl.arange(0, D)
    return to_dtype(tl.load(W + (row0 + d)[None, :] * C + c[:, None]), COMPUTE)


@triton.jit
def _linear_head(x_c, w, Bias, row0, D: tl.constexpr, COMPUTE: tl.constexpr, PRECISION: tl.constexpr):
    """x_c @ w + bias[row0 : row0 + D], rounded to the compute dtype as a Linear's output is."""
    d = tl.arange(0, D)
    return to_dtype(dot(x_c, w, PRECISION) + tl.load(Bias + row0 + d).to(tl.float32)[None, :], COMPUTE)


@cached_launch
@triton.autotune(configs=_configs(), key=["C", "HEADS", "HIDDEN", "KX", "KY", "ROPE", "DTYPES", "PRECISION", "KV_TMA"],
                 prune_configs_by=None if INTERPRET else {"early_config_prune": _prune})
@triton.jit
def nad_block_fwd(
    X, OUT, KV, KV_DESC, QKV_W, QKV_B, QN_W, QN_B, KN_W, KN_B, PROJ_W, PROJ_B, FC1_W, FC1_B, FC2_W, FC2_B, SIN, COS,
    sxb, sxx, sxy, sob, sox, soy,
    XS, YS, DX, DY, scale_log2, eps,
    C: tl.constexpr, HEADS: tl.constexpr, HIDDEN: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr,
    ROPE: tl.constexpr, COMPUTE: tl.constexpr, OUT_DTYPE: tl.constexpr,
    DTYPES: tl.constexpr, PRECISION: tl.constexpr, KV_TMA: tl.constexpr, TX: tl.constexpr, TY: tl.constexpr,
    BLOCK_N: tl.constexpr, BLOCK_H: tl.constexpr,
):
    """One query tile of one image through the whole block; the halo's normalised, rotated k and v
    come from ``KV`` (written by ``nad_block_kv``, contiguous ``[B, X, Y, 2C]``). ``KV_TMA`` (dilation
    1): they come through ``KV_DESC``, a descriptor of that buffer as ``[B, X, Y, 2 * HEADS, D]``, in
    bands of the halo's rows fetched by the tensor memory accelerator (``na2d/tma_kernels.py``'s main
    loop); else by per-token gathers."""
    D: tl.constexpr = C // HEADS
    gx, gy, lx, ly, qi, qj, qx, qy, q_valid, first_x, first_y, rows, cols = _query_tile(
        XS, YS, DX, DY, KX, KY, False, False, TX, TY)
    if KV_TMA:
        HC: tl.constexpr = triton.next_power_of_2(TY + KY - 1)
        HR: tl.constexpr = (_TMA_BAND + HC - 1) // HC
        wx = _window_start(qi, lx, KX, False) - first_x
        wy = _window_start(qj, ly, KY, False) - first_y
        ry = (tl.arange(0, HR * HC) % HC)[None, :] - wy[:, None]
        in_y = (ry >= 0) & (ry < KY)
    b = tl.program_id(1).to(tl.int64)
    x_base = X + b * sxb
    kv_base = KV + b * XS * YS * 2 * C
    c = tl.arange(0, C)
    d = tl.arange(0, D)

    p = tl.zeros((TX * TY, C), dtype=tl.float32)  # proj(a) before its bias, summed head by head
    for h in range(HEADS):
        x_c = to_dtype(_tokens(x_base, qx, qy, q_valid, sxx, sxy, C), COMPUTE)
        q = _linear_head(x_c, _head_weight(QKV_W, h * D, C, D, COMPUTE), QKV_B, h * D, D, COMPUTE, PRECISION)
        q = to_dtype(_norm_rope(q.to(tl.float32), QN_W, QN_B, eps, qx, qy, q_valid, SIN, COS, XS, COMPUTE, D, ROPE),
                     COMPUTE)

        m_i = tl.full((TX * TY,), float("-inf"), tl.float32)
        l_i = tl.zeros((TX * TY,), tl.float32)
        acc = tl.zeros((TX * TY, D), tl.float32)
        if KV_TMA:
            for r0 in range(first_x, first_x + rows, HR):
                k = KV_DESC.load([tl.program_id(1), r0, first_y, h, 0]).reshape(HR * HC, D)
                v = KV_DESC.load([tl.program_id(1), r0, first_y, HEADS + h, 0]).reshape(HR * HC, D)
                visible = _band_visible(r0, first_x, wx, in_y, HC, HR * HC, KX)
                m_i, l_i, acc = _attend_chunk(q, k, v, visible, m_i, l_i, acc, scale_log2, COMPUTE, PRECISION)
        else:
            for n0 in range(0, rows * cols, BLOCK_N):
                k_valid, ki, kj, kx, ky = _halo_chunk(n0, rows, cols, first_x, first_y, gx, gy, DX, DY, BLOCK_N)
                kv_rows = kv_base + ((kx * YS + ky) * 2 * C + h * D)[:, None] + d[None, :]
                k = tl.load(kv_rows, mask=k_valid[:, None], other=0.0)
                v = tl.load(kv_rows + C, mask=k_valid[:, None], other=0.0)
                visible = _in_window(qi, qj, ki, kj, lx, ly, KX, KY, False, False) & k_valid[None, :]
                m_i, l_i, acc = _attend_chunk(q, k, v, visible, m_i, l_i, acc, scale_log2, COMPUTE, PRECISION)

        # Rows past the map's edge saw no keys; keep their (unstored) values finite.
        l_i = tl.where(q_valid, l_i, 1.0)
        a = to_dtype(acc / l_i[:, None], COMPUTE)
        w_p = tl.load(PROJ_W + c[None, :] * C + (h * D + d)[:, None])  # [D, C] = proj_w[:, head h].T
        p += dot(a, to_dtype(w_p, COMPUTE), PRECISION)

    p = to_dtype(p + tl.load(PROJ_B + c).to(tl.float32)[None, :], COMPUTE)
    x = _tokens(x_base, qx, qy, q_valid, sxx, sxy, C)
    y = to_dtype(x.to(tl.float32) + p.to(tl.float32), OUT_DTYPE)
    out = _plus_mlp(y, FC1_W, FC1_B, FC2_W, FC2_B, C, HIDDEN, COMPUTE, OUT_DTYPE, PRECISION, TX * TY, BLOCK_H)
    o_offsets = b * sob + qx * sox + qy * soy
    tl.store(OUT + o_offsets[:, None] + c[None, :], out, mask=q_valid[:, None])


# (BLOCK_M, num_warps, num_stages). A program holds its [BLOCK_M, C] rows of x and one head's two
# [C, D] weight slices in shared memory, which the head loop multi-buffers per pipeline stage: at
# C = 128 in fp32 or C = 256 in bf16 a 64-row tile with 3 stages asks for 232-240 KiB and no Hopper
# SM has that, so the space goes down to one stage and 16 rows and autotuning drops what does not fit.
KV_TILES = [(64, 4, 2), (64, 4, 1), (32, 4, 1), (16, 4, 1)]


def kv_gpu_configs() -> list[triton.Config]:
    """The row kernel's autotuning space on a GPU (the bounds-checked CPU tests run each of these)."""
    return [triton.Config({"BLOCK_M": m}, num_warps=warps, num_stages=stages) for m, warps, stages in KV_TILES]


@cached_launch
@triton.autotune(configs=[triton.Config({"BLOCK_M": 16}, num_warps=1, num_stages=1)] if INTERPRET else kv_gpu_configs(),
                 key=["C", "HEADS", "ROPE", "DTYPES", "PRECISION"])
@triton.jit
def nad_block_kv(
    X, KV, QKV_W, QKV_B, KN_W, KN_B, SIN, COS, M, XS, YS, sxb, sxx, sxy, eps,
    C: tl.constexpr, HEADS: tl.constexpr, ROPE: tl.constexpr, COMPUTE: tl.constexpr, DTYPES: tl.constexpr,
    PRECISION: tl.constexpr, BLOCK_M: tl.constexpr,
):
    """k = RoPE(LayerNorm(x @ Wk^T + bk)) and v = x @ Wv^T + bv of BLOCK_M tokens, written once as the
    contiguous ``[B, X, Y, 2C]`` (k's heads, then v's) that ``nad_block_fwd`` reads."""
    D: tl.constexpr = C // HEADS
    token = tl.program_id(0).to(tl.int64) * BLOCK_M + tl.arange(0, BLOCK_M)
    valid = token < M
    b, px, py = token // (XS * YS), (token // YS) % XS, token % YS
    x_c = to_dtype(_tokens(X + b[:, None] * sxb, px, py, valid, sxx, sxy, C), COMPUTE)
    d = tl.arange(0, D)
    for h in range(HEADS):
        k = _linear_head(x_c, _head_weight(QKV_W, C + h * D, C, D, COMPUTE), QKV_B, C + h * D, D, COMPUTE, PRECISION)
        k = to_dtype(_norm_rope(k.to(tl.float32), KN_W, KN_B, eps, px, py, valid, SIN, COS, XS, COMPUTE, D, ROPE),
                     COMPUTE)
        v = _linear_head(x_c, _head_weight(QKV_W, 2 * C + h * D, C, D, COMPUTE), QKV_B, 2 * C + h * D, D, COMPUTE,
                         PRECISION)
        rows = KV + (token * 2 * C + h * D)[:, None] + d[None, :]
        tl.store(rows, k, mask=valid[:, None])
        tl.store(rows + C, v, mask=valid[:, None])
