"""The Triton kernels of ``proj_residual_mlp``: one pass over the tokens, the MLP's hidden on chip.

Each program owns ``BLOCK_M`` tokens (rows of the flattened ``[M, C]`` maps). It reads its rows of
``attn`` and ``x`` once, computes ``y = x + proj(attn)`` (the proj weight streamed in ``BLOCK_K``-row
slices), then walks the hidden width in ``BLOCK_H`` slices: ``relu(y @ fc1[slice].T + b)`` lives in
registers only long enough to be multiplied into fc2's accumulator. It writes ``out`` once. Per token
that is ``3 C`` elements of memory traffic against the ``2C + 3C + 5C + 8C + 5C + 3C = 26 C`` of the
six eager kernels it replaces (proj, add, fc1, ReLU, fc2, add). The weights (``9 C^2`` elements, any float dtype,
cast as they are loaded) are re-read by every program from L2. The backward (below) recomputes the
hidden slice by slice in the same way and never stores it either.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from .._launch import cached_launch
from .._triton_math import INTERPRET, dot, to_dtype

TL_DTYPES = {torch.float32: tl.float32, torch.bfloat16: tl.bfloat16, torch.float16: tl.float16}


def dtype_arguments(compute_dtype: torch.dtype, out_dtype: torch.dtype) -> dict:
    """COMPUTE and OUT_DTYPE for a kernel, and DTYPES naming them for its autotuning key: the tl dtypes
    themselves cannot be the key, since Triton's on-disk cache of tuning results
    (TRITON_CACHE_AUTOTUNING=1) writes the key as JSON."""
    return dict(COMPUTE=TL_DTYPES[compute_dtype], OUT_DTYPE=TL_DTYPES[out_dtype],
                DTYPES=f"{compute_dtype}->{out_dtype}".replace("torch.", ""))

# (BLOCK_M, BLOCK_H, BLOCK_K, num_warps, num_stages). Every program reads all 9 C^2 weights (from L2),
# so the weight traffic is (M / BLOCK_M) * 9 C^2 elements: a tall row tile keeps it well under the
# activations' 3 C M, as long as the two [BLOCK_M, C] fp32 accumulators fit the registers (_prune).
TILES = [(64, 16, 16, 4, 2), (64, 32, 32, 4, 2), (64, 64, 64, 4, 2), (64, 64, 32, 8, 3), (128, 32, 32, 8, 2), (128, 64, 32, 8, 2),
         (128, 64, 64, 8, 3), (256, 32, 32, 8, 2), (256, 64, 64, 8, 2)]
MAX_ACCUMULATOR = 128 * 128  # BLOCK_M * C: a [BLOCK_M, C] fp32 tile of 64 KiB, 64 registers a thread at 8 warps


def weight_grad_tiles(C: int, hidden: int) -> tuple[int, int, int]:
    """(BLOCK_M, BLOCK_H, num_warps) of the weight-gradient kernel: its two fp32 accumulators,
    [BLOCK_H, C] and [C, BLOCK_H], stay within 64 KiB together."""
    if INTERPRET:
        return 16, 16, 1
    block_h = next(h for h in (64, 32, 16) if hidden % h == 0 and h * C <= 64 * 128)
    return 64, block_h, 8


def _configs() -> list[triton.Config]:
    if INTERPRET:  # one small tile keeps CPU tests quick and exercises the row and slice masks
        return [triton.Config({"BLOCK_M": 16, "BLOCK_H": 16, "BLOCK_K": 16}, num_warps=1, num_stages=1)]
    return gpu_configs()


def gpu_configs(C: int | None = None, hidden: int | None = None) -> list[triton.Config]:
    """The row kernels' autotuning space on a GPU; with the widths, pruned as the GPU prunes it for them
    (the bounds-checked CPU tests and ``tests/surge_ops/probe_tail_tiles.py`` run each of these)."""
    space = [triton.Config({"BLOCK_M": m, "BLOCK_H": h, "BLOCK_K": k}, num_warps=w, num_stages=s)
             for m, h, k, w, s in TILES]
    return space if C is None else _prune(space, {}, C=C, HIDDEN=hidden)


def _prune(configs, named_args, **kwargs):
    """Slices must tile the widths exactly (the widths are powers of two, the hidden a multiple of 16),
    and the accumulators must fit the registers."""
    C, hidden = kwargs.get("C", named_args.get("C")), kwargs.get("HIDDEN", named_args.get("HIDDEN"))
    fits = [c for c in configs if hidden % c.kwargs["BLOCK_H"] == 0 and c.kwargs["BLOCK_K"] <= C
            and c.kwargs["BLOCK_M"] * C <= MAX_ACCUMULATOR]
    return fits or [min(configs, key=lambda c: c.kwargs["BLOCK_M"] * c.kwargs["BLOCK_H"])]  # (64, 16, 16) fits all


@triton.jit
def _residual_stream(A, X, PROJ_W, PROJ_B, rows, row_ok, stride_a, stride_x, C: tl.constexpr,
                     COMPUTE: tl.constexpr, OUT_DTYPE: tl.constexpr, PRECISION: tl.constexpr,
                     BLOCK_M: tl.constexpr, BLOCK_K: tl.constexpr):
    """y = x + proj(attn) for a tile of rows, rounded as eager torch rounds it (stream dtype)."""
    cols = tl.arange(0, C)
    p = tl.zeros((BLOCK_M, C), dtype=tl.float32)  # p[m, n] = sum_k attn[m, k] * proj_w[n, k]
    for k0 in range(0, C, BLOCK_K):
        ks = k0 + tl.arange(0, BLOCK_K)
        a = tl.load(A + rows[:, None] * stride_a + ks[None, :], mask=row_ok, other=0.0)
        w = tl.load(PROJ_W + cols[None, :] * C + ks[:, None])  # [BLOCK_K, C] = proj_w[:, ks].T
        p += dot(to_dtype(a, COMPUTE), to_dtype(w, COMPUTE), PRECISION)
    p = to_dtype(p + tl.load(PROJ_B + cols).to(tl.float32)[None, :], COMPUTE)
    x = tl.load(X + rows[:, None] * stride_x + cols[None, :], mask=row_ok, other=0.0)
    return to_dtype(x.to(tl.float32) + p.to(tl.float32), OUT_DTYPE)


@triton.jit
def _hidden_slice(y_c, FC1_W, FC1_B, hs, C: tl.constexpr, COMPUTE: tl.constexpr, PRECISION: tl.constexpr):
    """relu(fc1(y))[:, hs] in the compute dtype."""
    cols = tl.arange(0, C)
    w1 = tl.load(FC1_W + hs[None, :] * C + cols[:, None])  # [C, BLOCK_H] = fc1_w[hs].T
    z = dot(y_c, to_dtype(w1, COMPUTE), PRECISION) + tl.load(FC1_B + hs).to(tl.float32)[None, :]
    return to_dtype(tl.maximum(z, 0.0), COMPUTE)


@cached_launch
@triton.autotune(configs=_configs(), key=["C", "HIDDEN", "DTYPES", "PRECISION"],
                 prune_configs_by=None if INTERPRET else {"early_config_prune": _prune})
@triton.jit
def proj_residual_mlp_fwd(
    A, X, OUT, PROJ_W, PROJ_B, FC1_W, FC1_B, FC2_W, FC2_B, M,
    stride_a, stride_x, stride_out,
    C: tl.constexpr, HIDDEN: tl.constexpr, COMPUTE: tl.constexpr, OUT_DTYPE: tl.constexpr, DTYPES: tl.constexpr,
    PRECISION: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_H: tl.constexpr, BLOCK_K: tl.constexpr,
):
    rows = tl.program_id(0).to(tl.int64) * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = (rows < M)[:, None]
    cols = tl.arange(0, C)
    y = _residual_stream(A, X, PROJ_W, PROJ_B, rows, row_ok, stride_a, stride_x, C, COMPUTE, OUT_DTYPE, PRECISION,
                         BLOCK_M, BLOCK_K)
    out = _plus_mlp(y, FC1_W, FC1_B, FC2_W, FC2_B, C, HIDDEN, COMPUTE, OUT_DTYPE, PRECISION, BLOCK_M, BLOCK_H)
    tl.store(OUT + rows[:, None] * stride_out + cols[None, :], out, mask=row_ok)


@triton.jit
def _plus_mlp(y, FC1_W, FC1_B, FC2_W, FC2_B, C: tl.constexpr, HIDDEN: tl.constexpr, COMPUTE: tl.constexpr,
              OUT_DTYPE: tl.constexpr, PRECISION: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_H: tl.constexpr):
    """y + fc2(relu(fc1(y))) for a [BLOCK_M, C] tile, the hidden walked in BLOCK_H slices that never
    leave the registers; rounded as the eager chain rounds it."""
    cols = tl.arange(0, C)
    y_c = to_dtype(y, COMPUTE)
    m = tl.zeros((BLOCK_M, C), dtype=tl.float32)
    for h0 in range(0, HIDDEN, BLOCK_H):
        hs = h0 + tl.arange(0, BLOCK_H)
        h = _hidden_slice(y_c, FC1_W, FC1_B, hs, C, COMPUTE, PRECISION)
        w2 = tl.load(FC2_W + cols[None, :] * HIDDEN + hs[:, None])  # [BLOCK_H, C] = fc2_w[:, hs].T
        m += dot(h, to_dtype(w2, COMPUTE), PRECISION)
    m = to_dtype(m + tl.load(FC2_B + cols).to(tl.float32)[None, :], COMPUTE)
    return to_dtype(y.to(tl.float32) + m.to(tl.float32), OUT_DTYPE)


# ---------------------------------------------------------------------------------------------
# Backward. With g = d out: d m = g; d z = (g @ fc2_w) * (h > 0); d y = g + d z @ fc1_w;
# d x = d y; d attn = d y @ proj_w. The row kernel computes these (and stores y in the compute
# dtype for the next kernel); the weight kernel gives each program a hidden slice and a chunk of rows
# and accumulates fc1's and fc2's weight gradients over them in registers (fp32 partials, summed on
# the host); proj's weight gradient d y^T @ attn and the bias sums are plain torch ops on C-wide maps.
# ---------------------------------------------------------------------------------------------


@triton.jit
def _hidden_grad_slice(y_c, g_c, FC1_W, FC1_B, FC2_W, hs, C: tl.constexpr, HIDDEN: tl.constexpr,
                       COMPUTE: tl.constexpr, PRECISION: tl.constexpr):
    """(h, d z) for the hidden slice hs, both in the compute dtype."""
    cols = tl.arange(0, C)
    h = _hidden_slice(y_c, FC1_W, FC1_B, hs, C, COMPUTE, PRECISION)
    w2 = tl.load(FC2_W + cols[:, None] * HIDDEN + hs[None, :])  # [C, BLOCK_H] = fc2_w[:, hs]
    d_h = to_dtype(dot(g_c, to_dtype(w2, COMPUTE), PRECISION), COMPUTE)
    return h, tl.where(h > 0, d_h, 0.0).to(COMPUTE)


@cached_launch
@triton.autotune(configs=_configs(), key=["C", "HIDDEN", "DTYPES", "PRECISION"],
                 prune_configs_by=None if INTERPRET else {"early_config_prune": _prune})
@triton.jit
def proj_residual_mlp_bwd_rows(
    A, X, G, D_A, D_Y, Y_C, G_C, D_Y_C, H_OUT, D_Z_OUT, PROJ_W, PROJ_B, FC1_W, FC1_B, FC2_W, M,
    stride_a, stride_x, stride_g, stride_da, stride_dy, stride_yc, stride_hidden,
    C: tl.constexpr, HIDDEN: tl.constexpr, COMPUTE: tl.constexpr, OUT_DTYPE: tl.constexpr, DTYPES: tl.constexpr,
    PRECISION: tl.constexpr, STORE_HIDDEN: tl.constexpr, STORE_G_C: tl.constexpr, STORE_D_Y_C: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_H: tl.constexpr, BLOCK_K: tl.constexpr,
):
    """d x, d attn and y (compute dtype) of BLOCK_M rows; with STORE_HIDDEN also h and d z, for
    the weight gradients by matmul; with STORE_G_C / STORE_D_Y_C the incoming gradient and d y in the
    compute dtype (the weight gradients' operands; where they already are, nothing: G and D_Y serve).
    Y_C, G_C and D_Y_C share one row stride."""
    rows = tl.program_id(0).to(tl.int64) * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = (rows < M)[:, None]
    cols = tl.arange(0, C)
    y = _residual_stream(A, X, PROJ_W, PROJ_B, rows, row_ok, stride_a, stride_x, C, COMPUTE, OUT_DTYPE, PRECISION,
                         BLOCK_M, BLOCK_K)
    y_c = to_dtype(y, COMPUTE)
    compute_rows = rows[:, None] * stride_yc + cols[None, :]
    tl.store(Y_C + compute_rows, y_c, mask=row_ok)
    g = tl.load(G + rows[:, None] * stride_g + cols[None, :], mask=row_ok, other=0.0)
    g_c = to_dtype(g, COMPUTE)
    if STORE_G_C:
        tl.store(G_C + compute_rows, g_c, mask=row_ok)

    d_fc1_in = tl.zeros((BLOCK_M, C), dtype=tl.float32)  # d z @ fc1_w, the hidden's share of d y
    for h0 in range(0, HIDDEN, BLOCK_H):
        hs = h0 + tl.arange(0, BLOCK_H)
        h, d_z = _hidden_grad_slice(y_c, g_c, FC1_W, FC1_B, FC2_W, hs, C, HIDDEN, COMPUTE, PRECISION)
        if STORE_HIDDEN:
            offsets = rows[:, None] * stride_hidden + hs[None, :]
            tl.store(H_OUT + offsets, h, mask=row_ok)
            tl.store(D_Z_OUT + offsets, d_z, mask=row_ok)
        w1 = tl.load(FC1_W + hs[:, None] * C + cols[None, :])  # [BLOCK_H, C] = fc1_w[hs]
        d_fc1_in += dot(d_z, to_dtype(w1, COMPUTE), PRECISION)
    d_y = to_dtype(g.to(tl.float32) + to_dtype(d_fc1_in, COMPUTE).to(tl.float32), OUT_DTYPE)
    tl.store(D_Y + rows[:, None] * stride_dy + cols[None, :], d_y.to(D_Y.dtype.element_ty), mask=row_ok)

    d_y_c = to_dtype(d_y, COMPUTE)
    if STORE_D_Y_C:
        tl.store(D_Y_C + compute_rows, d_y_c, mask=row_ok)
    for k0 in range(0, C, BLOCK_K):  # d attn[:, ks] = d y @ proj_w[:, ks]
        ks = k0 + tl.arange(0, BLOCK_K)
        w = tl.load(PROJ_W + cols[:, None] * C + ks[None, :])  # [C, BLOCK_K]
        d_a = to_dtype(dot(d_y_c, to_dtype(w, COMPUTE), PRECISION), COMPUTE)
        tl.store(D_A + rows[:, None] * stride_da + ks[None, :], d_a.to(D_A.dtype.element_ty), mask=row_ok)


@cached_launch
@triton.jit
def proj_residual_mlp_bwd_weights(
    Y_C, G_C, FC1_W, FC1_B, FC2_W, D_FC1_W, D_FC1_B, D_FC2_W, M, rows_per_chunk,
    stride_yc, stride_g,
    C: tl.constexpr, HIDDEN: tl.constexpr, COMPUTE: tl.constexpr, PRECISION: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_H: tl.constexpr,
):
    """Program (chunk, slice): fp32 partial gradients of fc1_w[hs], fc1_b[hs], fc2_w[:, hs] over
    the chunk's rows, written to [chunk] of the partial buffers."""
    chunk, h0 = tl.program_id(0), tl.program_id(1) * BLOCK_H
    hs = h0 + tl.arange(0, BLOCK_H)
    cols = tl.arange(0, C)
    d_w1 = tl.zeros((BLOCK_H, C), dtype=tl.float32)
    d_w2 = tl.zeros((C, BLOCK_H), dtype=tl.float32)
    d_b1 = tl.zeros((BLOCK_H,), dtype=tl.float32)
    start = chunk.to(tl.int64) * rows_per_chunk
    for r0 in range(0, rows_per_chunk, BLOCK_M):
        rows = start + r0 + tl.arange(0, BLOCK_M)
        row_ok = (rows < M)[:, None]  # masked rows have g = 0, so d z = 0 and g^T h = 0 there
        y_c = tl.load(Y_C + rows[:, None] * stride_yc + cols[None, :], mask=row_ok, other=0.0)
        g_c = to_dtype(tl.load(G_C + rows[:, None] * stride_g + cols[None, :], mask=row_ok, other=0.0), COMPUTE)
        h, d_z = _hidden_grad_slice(y_c, g_c, FC1_W, FC1_B, FC2_W, hs, C, HIDDEN, COMPUTE, PRECISION)
        d_w1 += dot(tl.trans(d_z), y_c, PRECISION)
        d_w2 += dot(tl.trans(g_c), h, PRECISION)
        d_b1 += tl.sum(d_z.to(tl.float32), axis=0)
    base = chunk.to(tl.int64) * HIDDEN * C
    tl.store(D_FC1_W + base + hs[:, None] * C + cols[None, :], d_w1)
    tl.store(D_FC2_W + base + cols[:, None] * HIDDEN + hs[None, :], d_w2)
    tl.store(D_FC1_B + chunk.to(tl.int64) * HIDDEN + hs, d_b1)
