"""The Hopper main loop of the ``na2d`` forward: key/value halos fetched by the tensor memory
accelerator (TMA) into a multi-stage shared-memory ring and multiplied by warpgroup MMAs (wgmma).

The pointer-gather forward (``triton_kernels.py``) walks a tile's halo as a flattened list of
tokens: every key is an address computed per lane and loaded through registers, and the dots
cannot start before the whole chunk is in. Here the halo is a box in the tensor's own
coordinates ``[batch, x, y, head, channel]``: the tile's halo rows are fetched in bands of
``HR`` rows x ``HC`` columns by one TMA copy each (``HC`` the next power of two at or above the
tile's halo width, so a 8 x 8 tile with k = 9 fetches exactly its 16 x 16 halo), land in shared
memory in the swizzled layout wgmma reads, and Triton's software pipeliner keeps the next bands
in flight while the current one is multiplied. Box parts outside the tensor are filled with
zeros by the copy engine; they and every key outside a query's window are masked to -inf.

Windows are NATTEN's (``reference.axis_window``), per axis in map coordinates; dilation 1 only
(a dilated map is a set of interleaved sub-grids, which a host-side tensor descriptor cannot
express: those calls keep the pointer-gather kernel). ``PERSISTENT`` runs one program per
resident slot that walks many tiles, so the copy of the next tile's first band overlaps the
last band of the current one.

Checked on the CPU under ``TRITON_INTERPRET=1`` (which executes the descriptor loads and stores),
bounds-checked and against float64, for every tile the GPU may autotune to.
"""

from __future__ import annotations

import triton
import triton.language as tl

from .._triton_math import INTERPRET, dot as _dot, to_dtype as _to
from .triton_kernels import LOG2E, _window_start

# (TX, TY, BAND, num_warps, num_stages, persistent): query tile TX x TY, halo bands of about BAND
# keys (whole rows of the halo's width). M = TX * TY queries a program: 64 is one warpgroup's wgmma
# tile, 128 two warpgroups'. Bands of 256 keys (one band for a 8 x 8 tile at k = 9) spill registers
# (ptxas, sm_90a, D = 64), so none is offered.
TILES = [
    (8, 8, 128, 4, 3, False),
    (8, 8, 128, 4, 2, False),
    (8, 8, 128, 8, 3, False),
    (16, 8, 128, 8, 3, False),
    (8, 8, 128, 4, 3, True),
    (16, 8, 128, 8, 3, True),
]
INTERPRETER_TILE = (8, 8, 128, 4, 1, False)
# Programs resident per multiprocessor for the persistent grid (registers allow two of 4 warps).
PROGRAMS_PER_SM = 2


def halo_width(ty: int, ky: int) -> int:
    """HC: the columns a band fetches, the tile's widest halo rounded up to a power of two."""
    return triton.next_power_of_2(ty + ky - 1)


def band_rows(band: int, ty: int, ky: int) -> int:
    """HR: the halo rows of one band (the kernel computes the same)."""
    hc = halo_width(ty, ky)
    return (band + hc - 1) // hc


def config(tile) -> triton.Config:
    tx, ty, band, warps, stages, persistent = tile
    return triton.Config({"TX": tx, "TY": ty, "BAND": band, "PERSISTENT": persistent},
                         num_warps=warps, num_stages=stages, pre_hook=_set_block_shapes)


def tile_of(cfg: triton.Config) -> tuple:
    kw = cfg.kwargs
    return (kw["TX"], kw["TY"], kw["BAND"], cfg.num_warps, cfg.num_stages, kw["PERSISTENT"])


def _set_block_shapes(nargs) -> None:
    """The descriptors' boxes follow the config being run (autotuning tries several)."""
    tx, ty, d = nargs["TX"], nargs["TY"], nargs["D"]
    hc = halo_width(ty, nargs["KY"])
    hr = band_rows(nargs["BAND"], ty, nargs["KY"])
    nargs["q_desc"].block_shape = [1, tx, ty, 1, d]
    nargs["o_desc"].block_shape = [1, tx, ty, 1, d]
    nargs["k_desc"].block_shape = [1, hr, hc, 1, d]
    nargs["v_desc"].block_shape = [1, hr, hc, 1, d]


@triton.jit
def _attend_tile(q_desc, k_desc, v_desc, o_desc, LSE, tile, X, Y, H, KV_GROUP, qk_scale,
                 D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
                 PRECISION: tl.constexpr, TX: tl.constexpr, TY: tl.constexpr, BAND: tl.constexpr):
    """Output and lse of query tile ``tile`` (row-major over (batch * heads, tile x, tile y))."""
    HC: tl.constexpr = triton.next_power_of_2(TY + KY - 1)
    HR: tl.constexpr = (BAND + HC - 1) // HC
    M: tl.constexpr = TX * TY
    N: tl.constexpr = HR * HC
    tiles_y = tl.cdiv(Y, TY)
    tiles_x = tl.cdiv(X, TX)
    ty = tile % tiles_y
    tx = (tile // tiles_y) % tiles_x
    bh = tile // (tiles_y * tiles_x)
    b = bh // H
    h = bh % H
    hk = h // KV_GROUP
    x0 = tx * TX
    y0 = ty * TY
    # The halo: from the first query's window start to the last query's window end, per axis.
    first_x = tl.maximum(_window_start(x0, X, KX, CX), 0)
    first_y = tl.maximum(_window_start(y0, Y, KY, CY), 0)
    end_x = _window_start(tl.minimum(x0 + TX, X) - 1, X, KX, CX) + KX
    m = tl.arange(0, M)
    qi = x0 + m // TY
    qj = y0 + m % TY
    # Each query's window start relative to the halo origin; keys are tested as unsigned offsets.
    wx = _window_start(qi, X, KX, CX) - first_x
    wy = _window_start(qj, Y, KY, CY) - first_y
    n = tl.arange(0, N)
    ry = (n % HC)[None, :] - wy[:, None]
    in_y = (ry >= 0) & (ry < KY)

    q = q_desc.load([b, x0, y0, h, 0]).reshape(M, D)
    m_i = tl.full((M,), float("-inf"), tl.float32)
    l_i = tl.zeros((M,), tl.float32)
    acc = tl.zeros((M, D), tl.float32)
    for r0 in range(first_x, end_x, HR):
        k = k_desc.load([b, r0, first_y, hk, 0]).reshape(N, D)
        v = v_desc.load([b, r0, first_y, hk, 0]).reshape(N, D)
        rx = (r0 - first_x + n // HC)[None, :] - wx[:, None]
        visible = in_y & (rx >= 0) & (rx < KX)
        # Scaled before masking: scale = 0 is honoured (uniform weights), -inf * 0 never arises.
        s = tl.where(visible, _dot(q, tl.trans(k), PRECISION) * qk_scale, float("-inf"))
        m_new = tl.maximum(m_i, tl.max(s, 1))
        # A band may hold none of a query's keys (tiles taller than a band): keep exp2 away from
        # (-inf) - (-inf).
        m_use = tl.where(m_new > float("-inf"), m_new, 0.0)
        alpha = tl.exp2(m_i - m_use)
        p = tl.exp2(s - m_use[:, None])
        l_i = l_i * alpha + tl.sum(p, 1)
        acc = acc * alpha[:, None] + _dot(_to(p, v.dtype), v, PRECISION)
        m_i = m_new

    out = acc / l_i[:, None]
    o_desc.store([b, x0, y0, h, 0], _to(out, o_desc.dtype).reshape(1, TX, TY, 1, D))
    lse = (m_i + tl.log2(l_i)) / 1.4426950408889634
    rows = ((b.to(tl.int64) * X + qi) * Y + qj) * H + h
    tl.store(LSE + rows, lse, mask=(qi < X) & (qj < Y))


@triton.jit
def _na2d_fwd_tma_kernel(
    q_desc, k_desc, v_desc, o_desc, LSE, X, Y, H, KV_GROUP, qk_scale, BH,
    D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
    PRECISION: tl.constexpr, TX: tl.constexpr, TY: tl.constexpr, BAND: tl.constexpr, PERSISTENT: tl.constexpr,
):
    if PERSISTENT:
        num_tiles = BH * tl.cdiv(X, TX) * tl.cdiv(Y, TY)
        for tile in tl.range(tl.program_id(0), num_tiles, tl.num_programs(0), flatten=True):
            _attend_tile(q_desc, k_desc, v_desc, o_desc, LSE, tile, X, Y, H, KV_GROUP, qk_scale,
                         D, KX, KY, CX, CY, PRECISION, TX, TY, BAND)
    else:
        _attend_tile(q_desc, k_desc, v_desc, o_desc, LSE, tl.program_id(0), X, Y, H, KV_GROUP, qk_scale,
                     D, KX, KY, CX, CY, PRECISION, TX, TY, BAND)


def _configs() -> list[triton.Config]:
    return [config(INTERPRETER_TILE)] if INTERPRET else [config(tile) for tile in TILES]


na2d_fwd_tma = triton.autotune(configs=_configs(), key=["D", "KX", "KY", "PRECISION", "X", "Y"])(_na2d_fwd_tma_kernel)
