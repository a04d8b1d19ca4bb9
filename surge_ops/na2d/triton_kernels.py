"""Triton kernels of 2-D neighborhood attention (forward, dq, dk/dv) and the QK-LayerNorm + RoPE
prologue that ``na2d_qknorm_rope`` fuses into them.

Tiling. Each program owns a ``TX x TY`` tile of one dilation group: with dilation ``(dx, dy)`` the
map splits into ``dx * dy`` interleaved sub-grids (``x mod dx``, ``y mod dy``) and NATTEN's window
rule applies inside each one, so a tile is simply a dense rectangle of group coordinates and every
load is strided by the dilation. Along one axis the windows of consecutive queries start at a
non-decreasing position that moves by at most one (inward-shifted at the borders, see
``reference.axis_window``), so the union of a tile's windows, its halo, is one contiguous range:
``[start(first), start(last) + k)``, at most ``T + k - 1`` long. The kernels walk the 2-D halo
flattened into chunks of ``BLOCK`` keys and mask each (query, key) pair by window membership.

Backward, deterministically and without atomics: a query-centric kernel computes
``delta = rowsum(dO * O)`` and ``dq``; a key-centric kernel gives each key tile the queries whose
windows contain it (the inverse neighbourhood, again one contiguous range per axis) and
accumulates ``dk`` and ``dv`` in registers; grouped-query heads are summed inside it.

Softmax runs in base 2 (scores pre-multiplied by ``scale * log2(e)``) and in fp32; ``lse`` is
stored in natural-log units.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from .._launch import cached_launch
from .._limits import LOG2E
from .._triton_math import INTERPRET, dot as _dot, to_dtype as _to

# LOG2E inside the kernels (a global they read must be a constexpr)
LOG2E_C = tl.constexpr(LOG2E)
# The fp32 backward at 512^2 x 1 head ran 12x slower per element than at 256^2 x 2 heads (H100): the
# only compile-time difference is Triton's specialisation of H == 1, so the backward kernels do not
# specialise on the head counts (unconfirmed on the GPU at the time of writing; see docs/kernels.md).
NO_SPECIALIZE = ["H", "KV_GROUP"]


# (TX, TY, BLOCK, num_warps, num_stages). 16-bit inputs run tl.dot on tensor cores: larger query
# tiles reuse each loaded key more. IEEE fp32 runs tl.dot as FMA loops, where the halo's wasted
# (masked) products dominate: a smaller tile has a smaller halo per query ((T + k - 1)^2 / T^2).
TENSOR_CORE_TILES = [(8, 8, 64, 4, 2), (8, 8, 128, 4, 2), (8, 16, 64, 4, 2), (8, 16, 64, 8, 3), (16, 8, 64, 8, 2)]
FMA_TILES = [(4, 4, 32, 2, 2), (4, 8, 32, 4, 2), (4, 8, 64, 4, 2), (8, 8, 32, 4, 2), (8, 8, 64, 4, 2)]


def _config(block_name: str, tile) -> triton.Config:
    tx, ty, block, warps, stages = tile
    return triton.Config({"TX": tx, "TY": ty, block_name: block}, num_warps=warps, num_stages=stages)


def _tile_of_config(config: triton.Config, block_name: str) -> tuple:
    kw = config.kwargs
    return (kw["TX"], kw["TY"], kw[block_name], config.num_warps, config.num_stages)


def _configs(block_name: str) -> list[triton.Config]:
    """A small autotuning space of tile shapes; the interpreter gets one config so CPU tests are quick."""
    if INTERPRET:
        return [_config(block_name, (8, 8, 64, 4, 1))]
    tiles = dict.fromkeys(TENSOR_CORE_TILES + FMA_TILES)
    return [_config(block_name, tile) for tile in tiles]


def _pruner(block_name: str):
    def prune(configs, named_args, **kwargs):
        """Tries only the FMA tiles for IEEE fp32 dots, only the tensor-core tiles otherwise."""
        precision = kwargs.get("PRECISION", named_args.get("PRECISION"))
        fma = named_args["Q"].dtype == torch.float32 and precision == "ieee"
        wanted = set(FMA_TILES if fma else TENSOR_CORE_TILES)
        return [c for c in configs if _tile_of_config(c, block_name) in wanted] or configs

    return prune


# ----------------------------------------------------------------------------------------------
# Window geometry (group coordinates)
# ----------------------------------------------------------------------------------------------


@triton.jit
def _window_start(i, length, K: tl.constexpr, CAUSAL: tl.constexpr):
    """First key of query i's window on one axis; causal windows may start before 0."""
    if CAUSAL:
        start = i - K + 1
    else:
        start = tl.minimum(tl.maximum(i - K // 2, 0), length - K)
    return start


@triton.jit
def _first_query_seeing(j, length, K: tl.constexpr, CAUSAL: tl.constexpr):
    """Smallest query index whose window on this axis contains key j."""
    if CAUSAL:
        first = j
    else:
        first = tl.where(j - K + 1 <= 0, 0, j - K + 1 + K // 2)
    return first


@triton.jit
def _last_query_seeing(j, length, K: tl.constexpr, CAUSAL: tl.constexpr):
    """Largest query index whose window on this axis contains key j."""
    if CAUSAL:
        last = tl.minimum(j + K - 1, length - 1)
    else:
        last = tl.where(j >= length - K, length - 1, tl.minimum(j + K // 2, length - 1))
    return last


@triton.jit
def _tile_of_program(pid, X, Y, DX, DY, TX: tl.constexpr, TY: tl.constexpr):
    """(group x, tile x, group y, tile y) of a program; grid size is DX*tiles_x * DY*tiles_y."""
    tiles_x = tl.cdiv(tl.cdiv(X, DX), TX)
    tiles_y = tl.cdiv(tl.cdiv(Y, DY), TY)
    ty = pid % tiles_y
    rest = pid // tiles_y
    gy = rest % DY
    rest = rest // DY
    tx = rest % tiles_x
    gx = rest // tiles_x
    return gx, tx, gy, ty


@triton.jit
def _in_window(qi, qj, ki, kj, lx, ly, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr):
    """[M, N] mask: key (ki, kj) lies in the window of query (qi, qj) (group coordinates)."""
    sx = _window_start(qi, lx, KX, CX)[:, None]
    sy = _window_start(qj, ly, KY, CY)[:, None]
    return (ki[None, :] >= sx) & (ki[None, :] < sx + KX) & (kj[None, :] >= sy) & (kj[None, :] < sy + KY)


@triton.jit
def _query_tile(X, Y, DX, DY, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
                TX: tl.constexpr, TY: tl.constexpr):
    """This program's query tile and the key halo its windows need.

    Returns the dilation group's origin (gx, gy) and lengths (lx, ly); the queries' group
    coordinates (qi, qj), map coordinates (qx, qy) and validity; and the halo, one contiguous range
    per axis from the first query's window start to the last one's end: its first key
    (first_x, first_y) and extent (rows, cols).
    """
    gx, tx, gy, ty = _tile_of_program(tl.program_id(0), X, Y, DX, DY, TX, TY)
    lx = (X - gx + DX - 1) // DX
    ly = (Y - gy + DY - 1) // DY
    # Groups shorter than the longest one leave some programs without a tile: they store nothing
    # and their key loop is empty (cols = 0).
    active = (tx * TX < lx) & (ty * TY < ly)
    m = tl.arange(0, TX * TY)
    qi = tx * TX + m // TY
    qj = ty * TY + m % TY
    q_valid = (qi < tl.where(active, lx, 0)) & (qj < ly)
    first_x = tl.maximum(_window_start(tx * TX, lx, KX, CX), 0)
    first_y = tl.maximum(_window_start(ty * TY, ly, KY, CY), 0)
    rows = _window_start(tl.minimum(tx * TX + TX, lx) - 1, lx, KX, CX) + KX - first_x
    cols = _window_start(tl.minimum(ty * TY + TY, ly) - 1, ly, KY, CY) + KY - first_y
    cols = tl.where(active, cols, 0)
    return gx, gy, lx, ly, qi, qj, gx + DX * qi, gy + DY * qj, q_valid, first_x, first_y, rows, cols


@triton.jit
def _halo_chunk(n0, rows, cols, first_x, first_y, gx, gy, DX, DY, BLOCK_N: tl.constexpr):
    """Keys n0 .. n0 + BLOCK_N of a row-major ``rows x cols`` halo: validity, group coordinates
    (ki, kj) and map coordinates (kx, ky)."""
    n = n0 + tl.arange(0, BLOCK_N)
    ki = first_x + n // cols
    kj = first_y + n % cols
    return n < rows * cols, ki, kj, gx + DX * ki, gy + DY * kj


# ----------------------------------------------------------------------------------------------
# QK-LayerNorm + 2-D RoPE prologue (used by na2d_qknorm_rope)
# ----------------------------------------------------------------------------------------------


@triton.jit
def _norm_rope(x, W, Bias, eps, rows, cols, valid, SIN, COS, X, OUT_DTYPE: tl.constexpr,
               D: tl.constexpr, ROPE: tl.constexpr):
    """LayerNorm over D (affine), rounded to the input dtype as F.layer_norm returns it, then RoPE.

    ``x`` is fp32 [R, D]; ``rows``/``cols`` are the tokens' map positions. The RoPE tables are
    [X + Y, D/4] fp32 (row angles, then column angles), computed on the host exactly as the
    reference computes them. Returns fp32 values exactly representable in OUT_DTYPE.
    """
    d = tl.arange(0, D)
    w, b = tl.load(W + d).to(tl.float32), tl.load(Bias + d).to(tl.float32)
    return _norm_rope_by(x, w, b, eps, rows, cols, valid, SIN, COS, X, OUT_DTYPE, D, ROPE)


@triton.jit
def _norm_rope_by(x, w, b, eps, rows, cols, valid, SIN, COS, X, OUT_DTYPE: tl.constexpr,
                  D: tl.constexpr, ROPE: tl.constexpr):
    """:func:`_norm_rope` with the LayerNorm's weight and bias already loaded (fp32 [D])."""
    mean = tl.sum(x, 1) / D
    centered = x - mean[:, None]
    rstd = 1.0 / tl.sqrt(tl.sum(centered * centered, 1) / D + eps)
    y = centered * rstd[:, None] * w[None, :] + b[None, :]
    y = _to(y, OUT_DTYPE).to(tl.float32)
    if ROPE:
        y = _rotate(y, rows, cols, valid, SIN, COS, X, 1.0, D)
        y = _to(y, OUT_DTYPE).to(tl.float32)
    return y


@triton.jit
def _rotate(y, rows, cols, valid, SIN, COS, X, direction, D: tl.constexpr):
    """Rotates channel pairs (2p, 2p+1) by ``direction`` times the token's angle for band p."""
    BANDS: tl.constexpr = D // 4
    p = tl.arange(0, D // 2)
    along_rows = p < BANDS
    band = tl.where(along_rows, p, p - BANDS)
    table = tl.where(along_rows[None, :], rows[:, None], X + cols[:, None]) * BANDS + band[None, :]
    sin = tl.load(SIN + table, mask=valid[:, None], other=0.0) * direction
    cos = tl.load(COS + table, mask=valid[:, None], other=1.0)
    y0, y1 = tl.split(tl.reshape(y, (y.shape[0], D // 2, 2)))
    r0 = y0 * cos - y1 * sin
    r1 = y1 * cos + y0 * sin
    return tl.reshape(tl.join(r0, r1), (y.shape[0], D))


# ----------------------------------------------------------------------------------------------
# Forward
# ----------------------------------------------------------------------------------------------


@triton.jit
def _attend_chunk(q, k, v, visible, m_i, l_i, acc, scale_log2, dtype: tl.constexpr, PRECISION: tl.constexpr):
    """One chunk of keys of the online softmax (base 2, fp32): the running max, sum and output of
    every query after it, with P rounded to ``dtype`` for the P V product."""
    s = tl.where(visible, _dot(q, tl.trans(k), PRECISION) * scale_log2, float("-inf"))
    m_new = tl.maximum(m_i, tl.max(s, 1))
    # A chunk may hold none of a query's keys: keep exp2 away from (-inf) - (-inf).
    m_use = tl.where(m_new > float("-inf"), m_new, 0.0)
    alpha = tl.exp2(m_i - m_use)
    p = tl.exp2(s - m_use[:, None])
    return m_new, l_i * alpha + tl.sum(p, 1), acc * alpha[:, None] + _dot(_to(p, dtype), v, PRECISION)


@triton.jit
def _load_rows(ptr, offsets, mask, D: tl.constexpr):
    d = tl.arange(0, D)
    return tl.load(ptr + offsets[:, None] + d[None, :], mask=mask[:, None], other=0.0)


@triton.jit
def _na2d_fwd_kernel(
    Q, K, V, O, LSE,
    sqb, sqx, sqy, sqh, skb, skx, sky, skh, svb, svx, svy, svh, sob, sox, soy, soh,
    X, Y, H, KV_GROUP, DX, DY, scale_log2,
    QW, QB, KW, KB, SIN, COS, eps,
    D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
    NORM: tl.constexpr, ROPE: tl.constexpr, PRECISION: tl.constexpr,
    TX: tl.constexpr, TY: tl.constexpr, BLOCK_N: tl.constexpr,
):
    gx, gy, lx, ly, qi, qj, qx, qy, q_valid, first_x, first_y, rows, cols = _query_tile(
        X, Y, DX, DY, KX, KY, CX, CY, TX, TY)
    bh = tl.program_id(1)
    b = (bh // H).to(tl.int64)
    h = bh % H
    hk = h // KV_GROUP
    dtype = Q.dtype.element_ty

    q = _load_rows(Q + b * sqb + h * sqh, qx * sqx + qy * sqy, q_valid, D).to(tl.float32)
    if NORM:
        q = _norm_rope(q, QW, QB, eps, qx, qy, q_valid, SIN, COS, X, dtype, D, ROPE)
    q = _to(q, dtype)

    k_base = K + b * skb + hk * skh
    v_base = V + b * svb + hk * svh
    m_i = tl.full((TX * TY,), float("-inf"), tl.float32)
    l_i = tl.zeros((TX * TY,), tl.float32)
    acc = tl.zeros((TX * TY, D), tl.float32)
    for n0 in range(0, rows * cols, BLOCK_N):
        k_valid, ki, kj, kx, ky = _halo_chunk(n0, rows, cols, first_x, first_y, gx, gy, DX, DY, BLOCK_N)
        k = _load_rows(k_base, kx * skx + ky * sky, k_valid, D)
        if NORM:
            k = _to(_norm_rope(k.to(tl.float32), KW, KB, eps, kx, ky, k_valid, SIN, COS, X, dtype, D, ROPE), dtype)
        v = _load_rows(v_base, kx * svx + ky * svy, k_valid, D)
        visible = _in_window(qi, qj, ki, kj, lx, ly, KX, KY, CX, CY) & k_valid[None, :]
        m_i, l_i, acc = _attend_chunk(q, k, v, visible, m_i, l_i, acc, scale_log2, dtype, PRECISION)

    # Rows past the map's edge saw no keys; keep their (unstored) values finite.
    l_i = tl.where(q_valid, l_i, 1.0)
    out = acc / l_i[:, None]
    o_offsets = qx * sox + qy * soy
    d = tl.arange(0, D)
    tl.store(O + b * sob + h * soh + o_offsets[:, None] + d[None, :], _to(out, dtype), mask=q_valid[:, None])
    lse = (m_i + tl.log2(l_i)) / LOG2E_C
    tl.store(LSE + ((b * X + qx) * Y + qy) * H + h, lse, mask=q_valid)


# ----------------------------------------------------------------------------------------------
# Backward
# ----------------------------------------------------------------------------------------------


@triton.jit(do_not_specialize=NO_SPECIALIZE)
def _na2d_bwd_dq_kernel(
    Q, K, V, O, DO, DQ, LSE, DELTA,
    sqb, sqx, sqy, sqh, skb, skx, sky, skh, svb, svx, svy, svh, sob, sox, soy, soh,
    sdqb, sdqx, sdqy, sdqh,
    X, Y, H, KV_GROUP, DX, DY, scale_log2, scale,
    D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
    PRECISION: tl.constexpr, TX: tl.constexpr, TY: tl.constexpr, BLOCK_N: tl.constexpr,
):
    """dq of one query tile, and delta = rowsum(dO * O) for the key-centric kernel.

    ``O`` and ``DO`` share the strides ``so*`` (the op makes grad_out contiguous like out)."""
    gx, gy, lx, ly, qi, qj, qx, qy, q_valid, first_x, first_y, rows, cols = _query_tile(
        X, Y, DX, DY, KX, KY, CX, CY, TX, TY)
    bh = tl.program_id(1)
    b = (bh // H).to(tl.int64)
    h = bh % H
    hk = h // KV_GROUP
    dtype = Q.dtype.element_ty

    q = _load_rows(Q + b * sqb + h * sqh, qx * sqx + qy * sqy, q_valid, D)
    o_offsets = b * sob + h * soh + qx * sox + qy * soy
    do = _load_rows(DO, o_offsets, q_valid, D)
    o = _load_rows(O, o_offsets, q_valid, D)
    delta = tl.sum(do.to(tl.float32) * o.to(tl.float32), 1)
    row = ((b * X + qx) * Y + qy) * H + h
    tl.store(DELTA + row, delta, mask=q_valid)
    lse2 = tl.load(LSE + row, mask=q_valid, other=0.0) * LOG2E_C

    k_base = K + b * skb + hk * skh
    v_base = V + b * svb + hk * svh
    dq = tl.zeros((TX * TY, D), tl.float32)
    for n0 in range(0, rows * cols, BLOCK_N):
        k_valid, ki, kj, kx, ky = _halo_chunk(n0, rows, cols, first_x, first_y, gx, gy, DX, DY, BLOCK_N)
        k = _load_rows(k_base, kx * skx + ky * sky, k_valid, D)
        v = _load_rows(v_base, kx * svx + ky * svy, k_valid, D)
        s = _dot(q, tl.trans(k), PRECISION) * scale_log2
        visible = _in_window(qi, qj, ki, kj, lx, ly, KX, KY, CX, CY) & k_valid[None, :] & q_valid[:, None]
        p = tl.where(visible, tl.exp2(s - lse2[:, None]), 0.0)
        dp = _dot(do, tl.trans(v), PRECISION)
        ds = p * (dp - delta[:, None])
        dq += _dot(_to(ds, dtype), k, PRECISION)

    d = tl.arange(0, D)
    dq_ptr = DQ + b * sdqb + h * sdqh + (qx * sdqx + qy * sdqy)[:, None] + d[None, :]
    tl.store(dq_ptr, _to(dq * scale, DQ.dtype.element_ty), mask=q_valid[:, None])


@triton.jit(do_not_specialize=NO_SPECIALIZE)
def _na2d_bwd_dkdv_kernel(
    Q, K, V, DO, DK, DV, LSE, DELTA,
    sqb, sqx, sqy, sqh, skb, skx, sky, skh, svb, svx, svy, svh, sob, sox, soy, soh,
    sdkb, sdkx, sdky, sdkh, sdvb, sdvx, sdvy, sdvh,
    X, Y, H, KV_GROUP, DX, DY, scale_log2, scale,
    D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
    PRECISION: tl.constexpr, TX: tl.constexpr, TY: tl.constexpr, BLOCK_M: tl.constexpr,
):
    """dk and dv of one key tile (one key/value head), summed over the queries that see it."""
    gx, tx, gy, ty = _tile_of_program(tl.program_id(0), X, Y, DX, DY, TX, TY)
    lx = (X - gx + DX - 1) // DX
    ly = (Y - gy + DY - 1) // DY
    # Groups shorter than the longest one leave some programs without a tile: they store nothing.
    active = (tx * TX < lx) & (ty * TY < ly)
    H_KV = H // KV_GROUP
    bh = tl.program_id(1)
    b = (bh // H_KV).to(tl.int64)
    hk = bh % H_KV
    dtype = Q.dtype.element_ty

    n = tl.arange(0, TX * TY)
    ki = tx * TX + n // TY
    kj = ty * TY + n % TY
    k_valid = (ki < tl.where(active, lx, 0)) & (kj < ly)
    kx = gx + DX * ki
    ky = gy + DY * kj
    k = _load_rows(K + b * skb + hk * skh, kx * skx + ky * sky, k_valid, D)
    v = _load_rows(V + b * svb + hk * svh, kx * svx + ky * svy, k_valid, D)

    # The inverse neighbourhood: queries whose windows contain some key of the tile.
    first_x = _first_query_seeing(tx * TX, lx, KX, CX)
    first_y = _first_query_seeing(ty * TY, ly, KY, CY)
    rows = _last_query_seeing(tl.minimum(tx * TX + TX, lx) - 1, lx, KX, CX) + 1 - first_x
    cols = _last_query_seeing(tl.minimum(ty * TY + TY, ly) - 1, ly, KY, CY) + 1 - first_y
    cols = tl.where(active, cols, 0)

    dk = tl.zeros((TX * TY, D), tl.float32)
    dv = tl.zeros((TX * TY, D), tl.float32)
    for g in range(0, KV_GROUP):
        h = hk * KV_GROUP + g
        for m0 in range(0, rows * cols, BLOCK_M):
            m = m0 + tl.arange(0, BLOCK_M)
            q_valid = m < rows * cols
            qi = first_x + m // cols
            qj = first_y + m % cols
            qx = gx + DX * qi
            qy = gy + DY * qj
            q = _load_rows(Q + b * sqb + h * sqh, qx * sqx + qy * sqy, q_valid, D)
            do = _load_rows(DO + b * sob + h * soh, qx * sox + qy * soy, q_valid, D)
            row = ((b * X + qx) * Y + qy) * H + h
            lse2 = tl.load(LSE + row, mask=q_valid, other=0.0) * LOG2E_C
            delta = tl.load(DELTA + row, mask=q_valid, other=0.0)
            s = _dot(q, tl.trans(k), PRECISION) * scale_log2
            visible = _in_window(qi, qj, ki, kj, lx, ly, KX, KY, CX, CY) & q_valid[:, None] & k_valid[None, :]
            p = tl.where(visible, tl.exp2(s - lse2[:, None]), 0.0)
            dv += _dot(tl.trans(_to(p, dtype)), do, PRECISION)
            dp = _dot(do, tl.trans(v), PRECISION)
            ds = p * (dp - delta[:, None])
            dk += _dot(tl.trans(_to(ds, dtype)), q, PRECISION)

    d = tl.arange(0, D)
    dk_ptr = DK + b * sdkb + hk * sdkh + (kx * sdkx + ky * sdky)[:, None] + d[None, :]
    tl.store(dk_ptr, _to(dk * scale, DK.dtype.element_ty), mask=k_valid[:, None])
    dv_ptr = DV + b * sdvb + hk * sdvh + (kx * sdvx + ky * sdvy)[:, None] + d[None, :]
    tl.store(dv_ptr, _to(dv, DV.dtype.element_ty), mask=k_valid[:, None])


# ----------------------------------------------------------------------------------------------
# Row-wise QK-LayerNorm + RoPE, forward (materialise) and backward, for na2d_qknorm_rope
# ----------------------------------------------------------------------------------------------


@triton.jit
def _rows_of_block(block, X, Y, H, R, BLOCK_R: tl.constexpr):
    """Rows r = ((b*X + x)*Y + y)*H + h of one block and their token positions."""
    r = block * BLOCK_R + tl.arange(0, BLOCK_R)
    valid = r < R
    token = r // H
    return r, valid, token, (token // Y) % X, token % Y


@triton.jit
def _norm_rope_rows_kernel(
    SRC, DST, QW, QB, KW, KB, SIN, COS, eps, X, Y, H, R, src_token_stride, k_offset,
    D: tl.constexpr, ROPE: tl.constexpr, BLOCK_R: tl.constexpr,
):
    """DST[0] = RoPE(LayerNorm_q(q)), DST[1] = RoPE(LayerNorm_k(k)) for the q and k of the packed qkv
    (k starts ``k_offset`` elements after q); program (block, which), which = 0 for q, 1 for k.
    ``DST`` is contiguous [2, R, D]."""
    which = tl.program_id(1)
    d = tl.arange(0, D)
    if which == 0:  # the weights as loaded values: q's and k's may have different dtypes
        w, b = tl.load(QW + d).to(tl.float32), tl.load(QB + d).to(tl.float32)
    else:
        w, b = tl.load(KW + d).to(tl.float32), tl.load(KB + d).to(tl.float32)
    r, valid, token, x, y = _rows_of_block(tl.program_id(0), X, Y, H, R, BLOCK_R)
    h = r % H
    src = token.to(tl.int64) * src_token_stride + h * D + which * k_offset
    xin = _load_rows(SRC, src, valid, D).to(tl.float32)
    out = _norm_rope_by(xin, w, b, eps, x, y, valid, SIN, COS, X, DST.dtype.element_ty, D, ROPE)
    dst = (which.to(tl.int64) * R + r) * D
    tl.store(DST + dst[:, None] + d[None, :], _to(out, DST.dtype.element_ty), mask=valid[:, None])


@triton.jit
def _norm_rope_rows_bwd_kernel(
    SRC, GRAD, DSRC, QW, KW, SIN, COS, PARTIALS, eps, X, Y, H, R, src_token_stride, k_offset, blocks_per_program,
    D: tl.constexpr, ROPE: tl.constexpr, BLOCK_R: tl.constexpr,
):
    """Back-propagates the gradients of RoPE(LayerNorm(q)) and RoPE(LayerNorm(k)) to q and k;
    program (p, which) takes ``blocks_per_program`` row blocks of q (which = 0) or k (1) and writes
    its partial sums for that LayerNorm's weight and bias to PARTIALS[p, 2 * which] and
    [p, 2 * which + 1] (reduced by :func:`_sum_partials_kernel` in a fixed order: the result does not
    depend on timing).

    ``GRAD`` is contiguous [2, R, D] (q's rows, then k's; fp32 or bf16); ``DSRC`` shares SRC's layout (the
    packed dqkv); ``PARTIALS`` is contiguous [programs, 4, D] fp32."""
    which = tl.program_id(1)
    d = tl.arange(0, D)
    if which == 0:
        w = tl.load(QW + d).to(tl.float32)
    else:
        w = tl.load(KW + d).to(tl.float32)
    d_weight = tl.zeros([D], dtype=tl.float32)
    d_bias = tl.zeros([D], dtype=tl.float32)
    for i in range(blocks_per_program):
        r, valid, token, x, y = _rows_of_block(tl.program_id(0) * blocks_per_program + i, X, Y, H, R, BLOCK_R)
        h = r % H
        src = token.to(tl.int64) * src_token_stride + h * D + which * k_offset
        xin = _load_rows(SRC, src, valid, D).to(tl.float32)
        grad = _load_rows(GRAD, (which.to(tl.int64) * R + r) * D, valid, D).to(tl.float32)
        if ROPE:
            # RoPE is a rotation: its transpose rotates by the opposite angle.
            grad = _rotate(grad, x, y, valid, SIN, COS, X, -1.0, D)
        mean = tl.sum(xin, 1) / D
        centered = xin - mean[:, None]
        rstd = 1.0 / tl.sqrt(tl.sum(centered * centered, 1) / D + eps)
        normed = centered * rstd[:, None]
        dnormed = grad * w[None, :]
        dx = rstd[:, None] * (
            dnormed - (tl.sum(dnormed, 1) / D)[:, None] - normed * (tl.sum(dnormed * normed, 1) / D)[:, None]
        )
        tl.store(DSRC + src[:, None] + d[None, :], _to(dx, DSRC.dtype.element_ty), mask=valid[:, None])
        grad = tl.where(valid[:, None], grad, 0.0)
        d_weight += tl.sum(grad * normed, 0)
        d_bias += tl.sum(grad, 0)
    partial = PARTIALS + (tl.program_id(0) * 4 + 2 * which) * D + d
    tl.store(partial, d_weight)
    tl.store(partial + D, d_bias)


@triton.jit
def _sum_partials_kernel(PARTIALS, DQW, DQB, DKW, DKB, P, D: tl.constexpr, BLOCK_P: tl.constexpr):
    """The four LayerNorm parameter gradients, each into its own tensor and dtype: PARTIALS
    [P, 4, D] fp32 summed over P in a fixed order; program g sums column g (q weight, q bias,
    k weight, k bias)."""
    g = tl.program_id(0)
    d = tl.arange(0, D)
    total = tl.zeros([BLOCK_P, D], dtype=tl.float32)
    for start in range(0, P, BLOCK_P):
        p = start + tl.arange(0, BLOCK_P)
        total += tl.load(PARTIALS + (p[:, None] * 4 + g) * D + d[None, :], mask=(p < P)[:, None], other=0.0)
    total_d = tl.sum(total, 0)
    if g == 0:
        tl.store(DQW + d, total_d.to(DQW.dtype.element_ty))
    elif g == 1:
        tl.store(DQB + d, total_d.to(DQB.dtype.element_ty))
    elif g == 2:
        tl.store(DKW + d, total_d.to(DKW.dtype.element_ty))
    else:
        tl.store(DKB + d, total_d.to(DKB.dtype.element_ty))


def autotuned(kernel, block_name: str, keys=("D", "KX", "KY", "PRECISION")):
    """The kernel autotuned over tile shapes, keyed on head dim, kernel size (and, as Triton adds
    for every tensor argument, dtype)."""
    prune = None if INTERPRET else {"early_config_prune": _pruner(block_name)}
    return cached_launch(triton.autotune(configs=_configs(block_name), key=list(keys), prune_configs_by=prune)(kernel))


na2d_fwd = autotuned(_na2d_fwd_kernel, "BLOCK_N", keys=("D", "KX", "KY", "PRECISION", "NORM"))
na2d_bwd_dq = autotuned(_na2d_bwd_dq_kernel, "BLOCK_N")
na2d_bwd_dkdv = autotuned(_na2d_bwd_dkdv_kernel, "BLOCK_M")
norm_rope_rows = cached_launch(_norm_rope_rows_kernel)
norm_rope_rows_bwd = cached_launch(_norm_rope_rows_bwd_kernel)
sum_partials = cached_launch(_sum_partials_kernel)
