"""The Triton forward of ``proj_residual_mlp``: one pass over the tokens, the MLP's hidden on chip.

Each program owns ``BLOCK_M`` tokens (rows of the flattened ``[M, C]`` maps). It reads its rows of
``attn`` and ``x`` once, computes ``y = x + proj(attn)`` (the proj weight streamed in ``BLOCK_K``-row
slices), then walks the hidden width in ``BLOCK_H`` slices: ``relu(y @ fc1[slice].T + b)`` lives in
registers only long enough to be multiplied into fc2's accumulator. It writes ``out`` once. Per token
that is ``3 C`` elements of memory traffic against the ``2C + 3C + 5C + 8C + 5C + 3C = 26 C`` of the
six eager kernels it replaces (proj, add, fc1, ReLU, fc2, add). The weights (``9 C^2`` elements, any float dtype,
cast as they are loaded) are re-read by every program from L2.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from .._triton_math import INTERPRET, dot, to_dtype

TL_DTYPES = {torch.float32: tl.float32, torch.bfloat16: tl.bfloat16, torch.float16: tl.float16}

# (BLOCK_M, BLOCK_H, BLOCK_K, num_warps, num_stages). Every program reads all 9 C^2 weights (from L2),
# so the weight traffic is (M / BLOCK_M) * 9 C^2 elements: a tall row tile keeps it well under the
# activations' 3 C M, as long as the two [BLOCK_M, C] fp32 accumulators fit the registers (_prune).
TILES = [(64, 16, 16, 4, 2), (64, 32, 32, 4, 2), (64, 64, 64, 4, 2), (64, 64, 32, 8, 3), (128, 32, 32, 8, 2), (128, 64, 32, 8, 2),
         (128, 64, 64, 8, 3), (256, 32, 32, 8, 2), (256, 64, 64, 8, 2)]
MAX_ACCUMULATOR = 128 * 128  # BLOCK_M * C: a [BLOCK_M, C] fp32 tile of 64 KiB, 64 registers a thread at 8 warps


def _configs() -> list[triton.Config]:
    if INTERPRET:  # one small tile keeps CPU tests quick and exercises the row and slice masks
        return [triton.Config({"BLOCK_M": 16, "BLOCK_H": 16, "BLOCK_K": 16}, num_warps=1, num_stages=1)]
    return [triton.Config({"BLOCK_M": m, "BLOCK_H": h, "BLOCK_K": k}, num_warps=w, num_stages=s)
            for m, h, k, w, s in TILES]


def _prune(configs, named_args, **kwargs):
    """Slices must tile the widths exactly (the widths are powers of two, the hidden a multiple of 16),
    and the accumulators must fit the registers."""
    C, hidden = kwargs.get("C", named_args.get("C")), kwargs.get("HIDDEN", named_args.get("HIDDEN"))
    fits = [c for c in configs if hidden % c.kwargs["BLOCK_H"] == 0 and c.kwargs["BLOCK_K"] <= C
            and c.kwargs["BLOCK_M"] * C <= MAX_ACCUMULATOR]
    return fits or [min(configs, key=lambda c: c.kwargs["BLOCK_M"] * c.kwargs["BLOCK_H"])]  # (64, 16, 16) fits all


@triton.autotune(configs=_configs(), key=["C", "HIDDEN", "COMPUTE", "OUT_DTYPE", "PRECISION"],
                 prune_configs_by=None if INTERPRET else {"early_config_prune": _prune})
@triton.jit
def proj_residual_mlp_fwd(
    A, X, OUT, PROJ_W, PROJ_B, FC1_W, FC1_B, FC2_W, FC2_B, M,
    stride_a, stride_x, stride_out,
    C: tl.constexpr, HIDDEN: tl.constexpr, COMPUTE: tl.constexpr, OUT_DTYPE: tl.constexpr,
    PRECISION: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_H: tl.constexpr, BLOCK_K: tl.constexpr,
):
    rows = tl.program_id(0).to(tl.int64) * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = (rows < M)[:, None]
    cols = tl.arange(0, C)

    # y = x + proj(attn): p[m, n] = sum_k attn[m, k] * proj_w[n, k]
    p = tl.zeros((BLOCK_M, C), dtype=tl.float32)
    for k0 in range(0, C, BLOCK_K):
        ks = k0 + tl.arange(0, BLOCK_K)
        a = tl.load(A + rows[:, None] * stride_a + ks[None, :], mask=row_ok, other=0.0)
        w = tl.load(PROJ_W + cols[None, :] * C + ks[:, None])  # [BLOCK_K, C] = proj_w[:, ks].T
        p += dot(to_dtype(a, COMPUTE), to_dtype(w, COMPUTE), PRECISION)
    p = to_dtype(p + tl.load(PROJ_B + cols).to(tl.float32)[None, :], COMPUTE)
    x = tl.load(X + rows[:, None] * stride_x + cols[None, :], mask=row_ok, other=0.0)
    y = to_dtype(x.to(tl.float32) + p.to(tl.float32), OUT_DTYPE)
    y_c = to_dtype(y, COMPUTE)

    # m = fc2(relu(fc1(y))), hidden slice by hidden slice
    m = tl.zeros((BLOCK_M, C), dtype=tl.float32)
    for h0 in range(0, HIDDEN, BLOCK_H):
        hs = h0 + tl.arange(0, BLOCK_H)
        w1 = tl.load(FC1_W + hs[None, :] * C + cols[:, None])  # [C, BLOCK_H] = fc1_w[hs].T
        z = dot(y_c, to_dtype(w1, COMPUTE), PRECISION) + tl.load(FC1_B + hs).to(tl.float32)[None, :]
        h = to_dtype(tl.maximum(z, 0.0), COMPUTE)
        w2 = tl.load(FC2_W + cols[None, :] * HIDDEN + hs[:, None])  # [BLOCK_H, C] = fc2_w[:, hs].T
        m += dot(h, to_dtype(w2, COMPUTE), PRECISION)
    m = to_dtype(m + tl.load(FC2_B + cols).to(tl.float32)[None, :], COMPUTE)
    out = to_dtype(y.to(tl.float32) + m.to(tl.float32), OUT_DTYPE)
    tl.store(OUT + rows[:, None] * stride_out + cols[None, :], out, mask=row_ok)
