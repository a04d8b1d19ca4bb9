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

from .._launch import cached_launch
from .._triton_math import INTERPRET, dot as _dot, to_dtype as _to
from .triton_kernels import LOG2E, LOG2E_C, _first_query_seeing, _last_query_seeing, _window_start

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
# The backward kernels hold two [M, N] score tiles (P and dP) beside their accumulators (ptxas,
# sm_90a, D = 64, bf16): dq 158 registers with 64-key bands, 214-230 with 128; dk/dv (two
# accumulators, K and V as A operands) 233-249 with 32- or 64-key bands and spills with 128, so it
# gets none. At D = 128 dk/dv spills 40-212 bytes (correct, slower).
DQ_TILES = [
    (8, 8, 64, 4, 2, None),
    (8, 8, 64, 8, 2, None),
    (8, 8, 128, 8, 2, None),
    (8, 8, 32, 4, 3, None),
]
DKDV_TILES = [
    (8, 8, 64, 4, 2, None),
    (8, 8, 64, 8, 2, None),
    (8, 8, 32, 4, 3, None),
]
BACKWARD_INTERPRETER_TILE = (8, 8, 64, 4, 1, None)
DQ_BOXES = {"tile_boxes": ("q_desc", "o_desc", "do_desc", "dq_desc"), "halo_boxes": ("k_desc", "v_desc")}
DKDV_BOXES = {"tile_boxes": ("k_desc", "v_desc", "dk_desc", "dv_desc"), "halo_boxes": ("q_desc", "do_desc")}
# Programs resident per multiprocessor for the persistent grid (registers allow two of 4 warps).
PROGRAMS_PER_SM = 2


def halo_width(ty: int, ky: int) -> int:
    """HC: the columns a band fetches, the tile's widest halo rounded up to a power of two."""
    return triton.next_power_of_2(ty + ky - 1)


def band_rows(band: int, ty: int, ky: int) -> int:
    """HR: the halo rows of one band (the kernel computes the same)."""
    hc = halo_width(ty, ky)
    return (band + hc - 1) // hc


def config(tile, tile_boxes=("q_desc", "o_desc"), halo_boxes=("k_desc", "v_desc")) -> triton.Config:
    """A config whose pre-hook gives the descriptors named in ``tile_boxes`` the program's own tile
    as their box and those in ``halo_boxes`` one band of its halo (autotuning tries several)."""
    tx, ty, band, warps, stages, persistent = tile

    def set_boxes(nargs) -> None:
        d, ky = nargs["D"], nargs["KY"]
        for name in tile_boxes:
            nargs[name].block_shape = [1, tx, ty, 1, d]
        for name in halo_boxes:
            nargs[name].block_shape = [1, band_rows(band, ty, ky), halo_width(ty, ky), 1, d]

    kwargs = {"TX": tx, "TY": ty, "BAND": band}
    if persistent is not None:
        kwargs["PERSISTENT"] = persistent
    return triton.Config(kwargs, num_warps=warps, num_stages=stages, pre_hook=set_boxes)


def tile_of(cfg: triton.Config) -> tuple:
    kw = cfg.kwargs
    return (kw["TX"], kw["TY"], kw["BAND"], cfg.num_warps, cfg.num_stages, kw.get("PERSISTENT"))


@triton.jit
def _tile_origin(tile, X, Y, TX: tl.constexpr, TY: tl.constexpr):
    """(batch * heads row, tile origin x, y, and the tile's [TX * TY] coordinates) of tile number
    ``tile``, row-major over (row, tile x, tile y)."""
    tiles_y = tl.cdiv(Y, TY)
    tiles_x = tl.cdiv(X, TX)
    x0 = (tile // tiles_y) % tiles_x * TX
    y0 = tile % tiles_y * TY
    m = tl.arange(0, TX * TY)
    return tile // (tiles_y * tiles_x), x0, y0, x0 + m // TY, y0 + m % TY


@triton.jit
def _query_tile(tile, X, Y, H, KV_GROUP, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
                TX: tl.constexpr, TY: tl.constexpr):
    """Query tile ``tile`` (row-major over (batch * heads, tile x, tile y)): batch, head, key/value
    head, origin, the halo's first row and column and its end row (the first query's window start to
    the last query's window end, per axis), and each query's coordinates (qi, qj) and window start
    relative to the halo origin (wx, wy)."""
    bh, x0, y0, qi, qj = _tile_origin(tile, X, Y, TX, TY)
    b = bh // H
    h = bh % H
    first_x = tl.maximum(_window_start(x0, X, KX, CX), 0)
    first_y = tl.maximum(_window_start(y0, Y, KY, CY), 0)
    end_x = _window_start(tl.minimum(x0 + TX, X) - 1, X, KX, CX) + KX
    wx = _window_start(qi, X, KX, CX) - first_x
    wy = _window_start(qj, Y, KY, CY) - first_y
    return b, h, h // KV_GROUP, x0, y0, first_x, first_y, end_x, qi, qj, wx, wy


@triton.jit
def _band_visible(r0, first_x, wx, in_y, HC: tl.constexpr, N: tl.constexpr, KX: tl.constexpr):
    """[M, N] mask of the band starting at halo row r0: key in the query's window (keys are tested as
    offsets from the query's window start; ``in_y`` is the column test, the same for every band)."""
    n = tl.arange(0, N)
    rx = (r0 - first_x + n // HC)[None, :] - wx[:, None]
    return in_y & (rx >= 0) & (rx < KX)


@triton.jit
def _attend_tile(q_desc, k_desc, v_desc, o_desc, LSE, tile, X, Y, H, KV_GROUP, qk_scale,
                 D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
                 PRECISION: tl.constexpr, TX: tl.constexpr, TY: tl.constexpr, BAND: tl.constexpr):
    """Output and lse of one query tile."""
    HC: tl.constexpr = triton.next_power_of_2(TY + KY - 1)
    HR: tl.constexpr = (BAND + HC - 1) // HC
    M: tl.constexpr = TX * TY
    N: tl.constexpr = HR * HC
    b, h, hk, x0, y0, first_x, first_y, end_x, qi, qj, wx, wy = _query_tile(
        tile, X, Y, H, KV_GROUP, KX, KY, CX, CY, TX, TY)
    ry = (tl.arange(0, N) % HC)[None, :] - wy[:, None]
    in_y = (ry >= 0) & (ry < KY)

    q = q_desc.load([b, x0, y0, h, 0]).reshape(M, D)
    m_i = tl.full((M,), float("-inf"), tl.float32)
    l_i = tl.zeros((M,), tl.float32)
    acc = tl.zeros((M, D), tl.float32)
    for r0 in range(first_x, end_x, HR):
        k = k_desc.load([b, r0, first_y, hk, 0]).reshape(N, D)
        v = v_desc.load([b, r0, first_y, hk, 0]).reshape(N, D)
        visible = _band_visible(r0, first_x, wx, in_y, HC, N, KX)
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
    lse = (m_i + tl.log2(l_i)) / LOG2E_C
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


# ----------------------------------------------------------------------------------------------
# Backward: dq (query tiles over their key halo) and dk/dv (key tiles over their query halo)
# ----------------------------------------------------------------------------------------------


@triton.jit
def _na2d_bwd_dq_tma_kernel(
    q_desc, k_desc, v_desc, o_desc, do_desc, dq_desc, LSE, DELTA, X, Y, H, KV_GROUP, qk_scale, scale,
    D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
    PRECISION: tl.constexpr, TX: tl.constexpr, TY: tl.constexpr, BAND: tl.constexpr,
):
    """dq of one query tile, and delta = rowsum(dO * O) for the key-centric kernel."""
    HC: tl.constexpr = triton.next_power_of_2(TY + KY - 1)
    HR: tl.constexpr = (BAND + HC - 1) // HC
    M: tl.constexpr = TX * TY
    N: tl.constexpr = HR * HC
    b, h, hk, x0, y0, first_x, first_y, end_x, qi, qj, wx, wy = _query_tile(
        tl.program_id(0), X, Y, H, KV_GROUP, KX, KY, CX, CY, TX, TY)
    ry = (tl.arange(0, N) % HC)[None, :] - wy[:, None]
    in_y = (ry >= 0) & (ry < KY)

    q = q_desc.load([b, x0, y0, h, 0]).reshape(M, D)
    do = do_desc.load([b, x0, y0, h, 0]).reshape(M, D)
    o = o_desc.load([b, x0, y0, h, 0]).reshape(M, D)
    delta = tl.sum(do.to(tl.float32) * o.to(tl.float32), 1)
    q_valid = (qi < X) & (qj < Y)
    rows = ((b.to(tl.int64) * X + qi) * Y + qj) * H + h
    tl.store(DELTA + rows, delta, mask=q_valid)
    lse2 = tl.load(LSE + rows, mask=q_valid, other=0.0) * LOG2E_C

    dq = tl.zeros((M, D), tl.float32)
    for r0 in range(first_x, end_x, HR):
        k = k_desc.load([b, r0, first_y, hk, 0]).reshape(N, D)
        v = v_desc.load([b, r0, first_y, hk, 0]).reshape(N, D)
        visible = _band_visible(r0, first_x, wx, in_y, HC, N, KX)
        p = tl.where(visible, tl.exp2(_dot(q, tl.trans(k), PRECISION) * qk_scale - lse2[:, None]), 0.0)
        dp = _dot(do, tl.trans(v), PRECISION)
        ds = p * (dp - delta[:, None])
        dq += _dot(_to(ds, k.dtype), k, PRECISION)
    dq_desc.store([b, x0, y0, h, 0], _to(dq * scale, dq_desc.dtype).reshape(1, TX, TY, 1, D))


@triton.jit
def _na2d_bwd_dkdv_tma_kernel(
    q_desc, k_desc, v_desc, do_desc, dk_desc, dv_desc, LSE, DELTA, X, Y, H, KV_GROUP, qk_scale, scale,
    D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
    PRECISION: tl.constexpr, TX: tl.constexpr, TY: tl.constexpr, BAND: tl.constexpr,
):
    """dk and dv of one key tile (one key/value head), summed over the queries that see it: the
    tile's inverse neighbourhood, again one contiguous range per axis, walked in boxes of HR x HC
    queries (wider than one box on maps barely larger than the window, where one key is in many
    windows)."""
    HC: tl.constexpr = triton.next_power_of_2(TY + KY - 1)
    HR: tl.constexpr = (BAND + HC - 1) // HC
    M: tl.constexpr = TX * TY
    N: tl.constexpr = HR * HC
    H_KV = H // KV_GROUP
    bh, x0, y0, ki, kj = _tile_origin(tl.program_id(0), X, Y, TX, TY)
    b = bh // H_KV
    hk = bh % H_KV
    first_x = _first_query_seeing(x0, X, KX, CX)
    first_y = _first_query_seeing(y0, Y, KY, CY)
    end_x = _last_query_seeing(tl.minimum(x0 + TX, X) - 1, X, KX, CX) + 1
    end_y = _last_query_seeing(tl.minimum(y0 + TY, Y) - 1, Y, KY, CY) + 1

    k = k_desc.load([b, x0, y0, hk, 0]).reshape(M, D)
    v = v_desc.load([b, x0, y0, hk, 0]).reshape(M, D)
    n = tl.arange(0, N)
    dk = tl.zeros((M, D), tl.float32)
    dv = tl.zeros((M, D), tl.float32)
    for g in range(0, KV_GROUP):
        h = hk * KV_GROUP + g
        for r0 in range(first_x, end_x, HR):
            for c0 in range(first_y, end_y, HC):
                qi = r0 + n // HC
                qj = c0 + n % HC
                q_valid = (qi < end_x) & (qj < end_y)
                rx = ki[:, None] - _window_start(qi, X, KX, CX)[None, :]
                ry = kj[:, None] - _window_start(qj, Y, KY, CY)[None, :]
                visible = (rx >= 0) & (rx < KX) & (ry >= 0) & (ry < KY) & q_valid[None, :]
                q = q_desc.load([b, r0, c0, h, 0]).reshape(N, D)
                do = do_desc.load([b, r0, c0, h, 0]).reshape(N, D)
                rows = ((b.to(tl.int64) * X + qi) * Y + qj) * H + h
                lse2 = tl.load(LSE + rows, mask=q_valid, other=0.0) * LOG2E_C
                delta = tl.load(DELTA + rows, mask=q_valid, other=0.0)
                # Transposed scores [keys, queries]: the key tile is the wgmma M side.
                p = tl.where(visible, tl.exp2(_dot(k, tl.trans(q), PRECISION) * qk_scale - lse2[None, :]), 0.0)
                dv += _dot(_to(p, do.dtype), do, PRECISION)
                dp = _dot(v, tl.trans(do), PRECISION)
                ds = p * (dp - delta[None, :])
                dk += _dot(_to(ds, q.dtype), q, PRECISION)
    dk_desc.store([b, x0, y0, hk, 0], _to(dk * scale, dk_desc.dtype).reshape(1, TX, TY, 1, D))
    dv_desc.store([b, x0, y0, hk, 0], _to(dv, dv_desc.dtype).reshape(1, TX, TY, 1, D))


def _configs(tiles, interpreter_tile, **boxes) -> list[triton.Config]:
    return [config(interpreter_tile, **boxes)] if INTERPRET else [config(tile, **boxes) for tile in tiles]


_KEY = ["D", "KX", "KY", "CX", "CY", "PRECISION", "X", "Y"]
na2d_fwd_tma = cached_launch(triton.autotune(configs=_configs(TILES, INTERPRETER_TILE), key=_KEY)(_na2d_fwd_tma_kernel))
na2d_bwd_dq_tma = cached_launch(triton.autotune(configs=_configs(DQ_TILES, BACKWARD_INTERPRETER_TILE, **DQ_BOXES),
                                                key=_KEY)(_na2d_bwd_dq_tma_kernel))
na2d_bwd_dkdv_tma = cached_launch(triton.autotune(configs=_configs(DKDV_TILES, BACKWARD_INTERPRETER_TILE, **DKDV_BOXES),
                                                  key=_KEY)(_na2d_bwd_dkdv_tma_kernel))
