"""Triton kernels of neighborhood attention in its general form: rank 1, 2 or 3, stride, dilation,
causal axes and additional keys/values (the plain 2-D case keeps ``na2d/triton_kernels.py``).

Every rank runs as rank 3: a 1-D map is ``[1, 1, L]``, a 2-D one ``[X, Y, 1]``, with kernel 1 on the
unit axes. The window rule is not computed here: the host builds, per axis, a table of each query's
window start and of the first and last query whose window holds each key (``triton.py``,
``axis_tables``, from the reference's ``axis_window``), in dilation-group coordinates, and the kernels
read them. Windows (stride included: a query uses its leader's window) start at non-decreasing
positions along an axis, so a query tile's key halo and a key tile's query halo are one contiguous
range per axis, walked flattened in chunks and masked per (query, key) pair: the key in the query's
window, and, on a causal axis, not after the query.

Additional keys and values (``[B, n, heads_kv, D]``) are seen by every query: the forward and dq
walk them after the halo, in the same online softmax; their dk/dv is a reduction over all queries,
split over programs into fp32 partial sums that the host adds in a fixed order (no atomics).

Softmax in base 2 and fp32; ``lse`` in natural-log units, as ``na2d``'s kernels.
"""

from __future__ import annotations

import triton
import triton.language as tl

from .._launch import cached_launch
from .._limits import LOG2E
from .._triton_math import INTERPRET, dot as _dot, to_dtype as _to

# LOG2E inside the kernels (a global they read must be a constexpr)
LOG2E_C = tl.constexpr(LOG2E)
# The three tables of an axis (``triton.py``, ``axis_tables``): window start of each query, first and
# last query seeing each key. TABLES is [3 kinds, 3 axes, length] int32.
START, FIRST_QUERY, LAST_QUERY = tl.constexpr(0), tl.constexpr(1), tl.constexpr(2)

# (TX, TY, TZ, BLOCK, num_warps, num_stages) per rank: query (or key) tiles of 32 or 16 tokens. Their
# index vectors and the tables' loads hold many registers: 64-token tiles (or 32 with 64-key chunks)
# spill in bf16 (ptxas, sm_90a, D = 64: 255 registers, 104-944 bytes), 32-token ones use 200-255 and do
# not; exact fp32 (FMA dots) spills in dk/dv even at 16 (260-940 bytes: correct, slower).
TILES = {1: [(1, 1, 32, 32, 4, 2), (1, 1, 16, 16, 2, 2)],
         2: [(4, 8, 1, 32, 4, 2), (4, 4, 1, 16, 2, 2)],
         3: [(2, 4, 4, 32, 4, 2), (2, 2, 4, 16, 2, 2)]}
INTERPRETER_TILES = {1: (1, 1, 16, 16, 1, 1), 2: (4, 4, 1, 16, 1, 1), 3: (2, 2, 4, 16, 1, 1)}
# (BLOCK_E extra keys, BLOCK_M queries, num_warps, num_stages): 255 registers and spills at 64 queries
# (ptxas, sm_90a, D = 64), none at 32.
EXTRA_TILE = (16, 32, 4, 1)


@triton.jit
def _table(TABLES, kind: tl.constexpr, axis: tl.constexpr, LMAX, position):
    return tl.load(TABLES + (kind * 3 + axis) * LMAX + position)


@triton.jit
def _tile_coordinates(pid, X, Y, Z, DX, DY, DZ, TX: tl.constexpr, TY: tl.constexpr, TZ: tl.constexpr):
    """(dilation group, tile) per axis of program ``pid`` (tile z fastest, then group z, ...)."""
    tiles_x = tl.cdiv(tl.cdiv(X, DX), TX)
    tiles_y = tl.cdiv(tl.cdiv(Y, DY), TY)
    tiles_z = tl.cdiv(tl.cdiv(Z, DZ), TZ)
    tz = pid % tiles_z
    rest = pid // tiles_z
    gz = rest % DZ
    rest = rest // DZ
    ty = rest % tiles_y
    rest = rest // tiles_y
    gy = rest % DY
    rest = rest // DY
    tx = rest % tiles_x
    gx = rest // tiles_x
    return gx, tx, gy, ty, gz, tz


@triton.jit
def _tile(pid, X, Y, Z, DX, DY, DZ, TX: tl.constexpr, TY: tl.constexpr, TZ: tl.constexpr):
    """A tile of tokens of one dilation group: their group coordinates (i, j, l), map coordinates
    (x, y, z), validity, the group's origin and lengths, and the tile's first group coordinates."""
    gx, tx, gy, ty, gz, tz = _tile_coordinates(pid, X, Y, Z, DX, DY, DZ, TX, TY, TZ)
    lx = (X - gx + DX - 1) // DX
    ly = (Y - gy + DY - 1) // DY
    lz = (Z - gz + DZ - 1) // DZ
    m = tl.arange(0, TX * TY * TZ)
    i = tx * TX + m // (TY * TZ)
    j = ty * TY + (m // TZ) % TY
    k = tz * TZ + m % TZ
    valid = (i < lx) & (j < ly) & (k < lz)
    return (i, j, k, gx + DX * i, gy + DY * j, gz + DZ * k, valid, gx, gy, gz, lx, ly, lz,
            tx * TX, ty * TY, tz * TZ)


@triton.jit
def _key_halo(TABLES, LMAX, g, length, t0, T: tl.constexpr, D_, K: tl.constexpr, axis: tl.constexpr):
    """[first, end) in group coordinates of the keys a query tile's windows hold on one axis (empty
    where the tile holds no query: length - t0 <= 0)."""
    last = tl.minimum(t0 + T, length) - 1
    first = tl.maximum(_table(TABLES, START, axis, LMAX, g + D_ * t0), 0)
    end = _table(TABLES, START, axis, LMAX, g + D_ * tl.maximum(last, t0)) + K
    return first, tl.where(last >= t0, tl.minimum(end, length), first)


@triton.jit
def _query_halo(TABLES, LMAX, g, length, t0, T: tl.constexpr, D_, axis: tl.constexpr):
    """[first, end) in group coordinates of the queries whose windows hold a key of a key tile."""
    last = tl.minimum(t0 + T, length) - 1
    first = _table(TABLES, FIRST_QUERY, axis, LMAX, g + D_ * t0)
    end = _table(TABLES, LAST_QUERY, axis, LMAX, g + D_ * tl.maximum(last, t0)) + 1
    return first, tl.where(last >= t0, tl.maximum(end, first), first)


@triton.jit
def _query_tile_and_halo(TABLES, LMAX, X, Y, Z, H, KV_GROUP, DX, DY, DZ, KX: tl.constexpr, KY: tl.constexpr,
                         KZ: tl.constexpr, TX: tl.constexpr, TY: tl.constexpr, TZ: tl.constexpr):
    """The query tile of this program (axis 0: group and tile; axis 1: batch * heads), its batch, head
    and key/value head, its key halo (first key and extent per axis) and each query's window start
    ([queries, 1] per axis, group coordinates; queries past the map read the group origin's)."""
    (qi, qj, qk, qx, qy, qz, q_valid, gx, gy, gz, lx, ly, lz, t0x, t0y, t0z) = _tile(
        tl.program_id(0), X, Y, Z, DX, DY, DZ, TX, TY, TZ)
    bh = tl.program_id(1)
    h = bh % H
    first_x, end_x = _key_halo(TABLES, LMAX, gx, lx, t0x, TX, DX, KX, 0)
    first_y, end_y = _key_halo(TABLES, LMAX, gy, ly, t0y, TY, DY, KY, 1)
    first_z, end_z = _key_halo(TABLES, LMAX, gz, lz, t0z, TZ, DZ, KZ, 2)
    sx = _table(TABLES, START, 0, LMAX, tl.where(q_valid, qx, gx))[:, None]
    sy = _table(TABLES, START, 1, LMAX, tl.where(q_valid, qy, gy))[:, None]
    sz = _table(TABLES, START, 2, LMAX, tl.where(q_valid, qz, gz))[:, None]
    return (qi, qj, qk, qx, qy, qz, q_valid, gx, gy, gz, (bh // H).to(tl.int64), h, h // KV_GROUP,
            first_x, first_y, first_z, end_x - first_x, end_y - first_y, end_z - first_z, sx, sy, sz)


@triton.jit
def _box(n, first_x, first_y, first_z, cols, deps):
    """Group coordinates of the flattened box positions ``n`` (rows x cols x deps, row-major)."""
    return first_x + n // (cols * deps), first_y + (n // deps) % cols, first_z + n % deps


@triton.jit
def _sees(qi, qj, qk, sx, sy, sz, ki, kj, kk, KX: tl.constexpr, KY: tl.constexpr, KZ: tl.constexpr,
          CX: tl.constexpr, CY: tl.constexpr, CZ: tl.constexpr):
    """[queries, keys]: the key is in the query's window (starts sx, sy, sz) and, on a causal axis, not
    after it. Arguments are [queries, 1] and [1, keys] (or the transpose, for the key-centric kernel)."""
    rx = ki - sx
    ry = kj - sy
    rz = kk - sz
    seen = (rx >= 0) & (rx < KX) & (ry >= 0) & (ry < KY) & (rz >= 0) & (rz < KZ)
    if CX:
        seen = seen & (ki <= qi)
    if CY:
        seen = seen & (kj <= qj)
    if CZ:
        seen = seen & (kk <= qk)
    return seen


@triton.jit
def _rows(ptr, offsets, mask, D: tl.constexpr):
    d = tl.arange(0, D)
    return tl.load(ptr + offsets[:, None] + d[None, :], mask=mask[:, None], other=0.0)


@triton.jit
def _online_softmax(s, v, m_i, l_i, acc, dtype: tl.constexpr, PRECISION: tl.constexpr):
    """One chunk of scaled, masked (-inf) scores into the running max, sum and output."""
    m_new = tl.maximum(m_i, tl.max(s, 1))
    m_use = tl.where(m_new > float("-inf"), m_new, 0.0)
    alpha = tl.exp2(m_i - m_use)
    p = tl.exp2(s - m_use[:, None])
    return m_new, l_i * alpha + tl.sum(p, 1), acc * alpha[:, None] + _dot(_to(p, dtype), v, PRECISION)


@triton.jit
def _na_fwd_kernel(
    Q, K, V, EK, EV, O, LSE, TABLES, LMAX,
    sqb, sqx, sqy, sqz, sqh, skb, skx, sky, skz, skh, svb, svx, svy, svz, svh, sob, sox, soy, soz, soh,
    seb, sen, seh, sfb, sfn, sfh,
    X, Y, Z, H, KV_GROUP, DX, DY, DZ, NE, qk_scale,
    D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, KZ: tl.constexpr,
    CX: tl.constexpr, CY: tl.constexpr, CZ: tl.constexpr, PRECISION: tl.constexpr,
    TX: tl.constexpr, TY: tl.constexpr, TZ: tl.constexpr, BLOCK: tl.constexpr,
):
    """Output and lse of one query tile of one (batch, head): its key halo, then the additional keys."""
    (qi, qj, qk, qx, qy, qz, q_valid, gx, gy, gz, b, h, hk, first_x, first_y, first_z, rows, cols, deps,
     sx, sy, sz) = _query_tile_and_halo(TABLES, LMAX, X, Y, Z, H, KV_GROUP, DX, DY, DZ, KX, KY, KZ, TX, TY, TZ)
    dtype = Q.dtype.element_ty

    q = _to(_rows(Q + b * sqb + h * sqh, qx * sqx + qy * sqy + qz * sqz, q_valid, D), dtype)
    m_i = tl.full((TX * TY * TZ,), float("-inf"), tl.float32)
    l_i = tl.zeros((TX * TY * TZ,), tl.float32)
    acc = tl.zeros((TX * TY * TZ, D), tl.float32)
    k_base = K + b * skb + hk * skh
    v_base = V + b * svb + hk * svh
    for n0 in range(0, rows * cols * deps, BLOCK):
        n = n0 + tl.arange(0, BLOCK)
        k_valid = n < rows * cols * deps
        ki, kj, kk = _box(n, first_x, first_y, first_z, cols, deps)
        kx, ky, kz = gx + DX * ki, gy + DY * kj, gz + DZ * kk
        k = _rows(k_base, kx * skx + ky * sky + kz * skz, k_valid, D)
        v = _rows(v_base, kx * svx + ky * svy + kz * svz, k_valid, D)
        seen = _sees(qi[:, None], qj[:, None], qk[:, None], sx, sy, sz, ki[None, :], kj[None, :], kk[None, :],
                     KX, KY, KZ, CX, CY, CZ) & k_valid[None, :]
        s = tl.where(seen, _dot(q, tl.trans(k), PRECISION) * qk_scale, float("-inf"))
        m_i, l_i, acc = _online_softmax(s, v, m_i, l_i, acc, dtype, PRECISION)
    for e0 in range(0, NE, BLOCK):
        e = e0 + tl.arange(0, BLOCK)
        e_valid = e < NE
        k = _rows(EK + b * seb + hk * seh, e * sen, e_valid, D)
        v = _rows(EV + b * sfb + hk * sfh, e * sfn, e_valid, D)
        s = tl.where(e_valid[None, :], _dot(q, tl.trans(k), PRECISION) * qk_scale, float("-inf"))
        m_i, l_i, acc = _online_softmax(s, v, m_i, l_i, acc, dtype, PRECISION)

    l_i = tl.where(q_valid, l_i, 1.0)
    d = tl.arange(0, D)
    o_rows = O + b * sob + h * soh + (qx * sox + qy * soy + qz * soz)[:, None] + d[None, :]
    tl.store(o_rows, _to(acc / l_i[:, None], dtype), mask=q_valid[:, None])
    lse = (m_i + tl.log2(l_i)) / LOG2E_C
    tl.store(LSE + (((b * X + qx) * Y + qy) * Z + qz) * H + h, lse, mask=q_valid)


@triton.jit
def _na_bwd_dq_kernel(
    Q, K, V, EK, EV, O, DO, DQ, LSE, DELTA, TABLES, LMAX,
    sqb, sqx, sqy, sqz, sqh, skb, skx, sky, skz, skh, svb, svx, svy, svz, svh, sob, sox, soy, soz, soh,
    sdb, sdx, sdy, sdz, sdh, seb, sen, seh, sfb, sfn, sfh,
    X, Y, Z, H, KV_GROUP, DX, DY, DZ, NE, qk_scale, scale,
    D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, KZ: tl.constexpr,
    CX: tl.constexpr, CY: tl.constexpr, CZ: tl.constexpr, PRECISION: tl.constexpr,
    TX: tl.constexpr, TY: tl.constexpr, TZ: tl.constexpr, BLOCK: tl.constexpr,
):
    """dq of one query tile (its halo and the additional keys) and delta = rowsum(dO * O).
    ``O`` and ``DO`` share the strides ``so*`` (both contiguous)."""
    (qi, qj, qk, qx, qy, qz, q_valid, gx, gy, gz, b, h, hk, first_x, first_y, first_z, rows, cols, deps,
     sx, sy, sz) = _query_tile_and_halo(TABLES, LMAX, X, Y, Z, H, KV_GROUP, DX, DY, DZ, KX, KY, KZ, TX, TY, TZ)
    dtype = Q.dtype.element_ty

    q = _rows(Q + b * sqb + h * sqh, qx * sqx + qy * sqy + qz * sqz, q_valid, D)
    o_offsets = b * sob + h * soh + qx * sox + qy * soy + qz * soz
    do = _rows(DO, o_offsets, q_valid, D)
    delta = tl.sum(do.to(tl.float32) * _rows(O, o_offsets, q_valid, D).to(tl.float32), 1)
    row = (((b * X + qx) * Y + qy) * Z + qz) * H + h
    tl.store(DELTA + row, delta, mask=q_valid)
    lse2 = tl.load(LSE + row, mask=q_valid, other=0.0) * LOG2E_C

    dq = tl.zeros((TX * TY * TZ, D), tl.float32)
    k_base = K + b * skb + hk * skh
    v_base = V + b * svb + hk * svh
    for n0 in range(0, rows * cols * deps, BLOCK):
        n = n0 + tl.arange(0, BLOCK)
        k_valid = n < rows * cols * deps
        ki, kj, kk = _box(n, first_x, first_y, first_z, cols, deps)
        kx, ky, kz = gx + DX * ki, gy + DY * kj, gz + DZ * kk
        k = _rows(k_base, kx * skx + ky * sky + kz * skz, k_valid, D)
        v = _rows(v_base, kx * svx + ky * svy + kz * svz, k_valid, D)
        seen = _sees(qi[:, None], qj[:, None], qk[:, None], sx, sy, sz, ki[None, :], kj[None, :], kk[None, :],
                     KX, KY, KZ, CX, CY, CZ) & k_valid[None, :] & q_valid[:, None]
        p = tl.where(seen, tl.exp2(_dot(q, tl.trans(k), PRECISION) * qk_scale - lse2[:, None]), 0.0)
        ds = p * (_dot(do, tl.trans(v), PRECISION) - delta[:, None])
        dq += _dot(_to(ds, dtype), k, PRECISION)
    for e0 in range(0, NE, BLOCK):
        e = e0 + tl.arange(0, BLOCK)
        e_valid = e < NE
        k = _rows(EK + b * seb + hk * seh, e * sen, e_valid, D)
        v = _rows(EV + b * sfb + hk * sfh, e * sfn, e_valid, D)
        seen = e_valid[None, :] & q_valid[:, None]
        p = tl.where(seen, tl.exp2(_dot(q, tl.trans(k), PRECISION) * qk_scale - lse2[:, None]), 0.0)
        ds = p * (_dot(do, tl.trans(v), PRECISION) - delta[:, None])
        dq += _dot(_to(ds, dtype), k, PRECISION)

    d = tl.arange(0, D)
    dq_rows = DQ + b * sdb + h * sdh + (qx * sdx + qy * sdy + qz * sdz)[:, None] + d[None, :]
    tl.store(dq_rows, _to(dq * scale, DQ.dtype.element_ty), mask=q_valid[:, None])


@triton.jit
def _na_bwd_dkdv_kernel(
    Q, K, V, DO, DK, DV, LSE, DELTA, TABLES, LMAX,
    sqb, sqx, sqy, sqz, sqh, skb, skx, sky, skz, skh, svb, svx, svy, svz, svh, sob, sox, soy, soz, soh,
    sdkb, sdkx, sdky, sdkz, sdkh, sdvb, sdvx, sdvy, sdvz, sdvh,
    X, Y, Z, H, KV_GROUP, DX, DY, DZ, qk_scale, scale,
    D: tl.constexpr, KX: tl.constexpr, KY: tl.constexpr, KZ: tl.constexpr,
    CX: tl.constexpr, CY: tl.constexpr, CZ: tl.constexpr, PRECISION: tl.constexpr,
    TX: tl.constexpr, TY: tl.constexpr, TZ: tl.constexpr, BLOCK: tl.constexpr,
):
    """dk and dv of one key tile of one key/value head, summed over the queries (of every query head
    of its group) whose windows hold one of its keys."""
    (ki, kj, kk, kx, ky, kz, k_valid, gx, gy, gz, lx, ly, lz, t0x, t0y, t0z) = _tile(
        tl.program_id(0), X, Y, Z, DX, DY, DZ, TX, TY, TZ)
    H_KV = H // KV_GROUP
    bh = tl.program_id(1)
    b = (bh // H_KV).to(tl.int64)
    hk = bh % H_KV
    dtype = Q.dtype.element_ty
    first_x, end_x = _query_halo(TABLES, LMAX, gx, lx, t0x, TX, DX, 0)
    first_y, end_y = _query_halo(TABLES, LMAX, gy, ly, t0y, TY, DY, 1)
    first_z, end_z = _query_halo(TABLES, LMAX, gz, lz, t0z, TZ, DZ, 2)
    rows, cols, deps = end_x - first_x, end_y - first_y, end_z - first_z

    k = _rows(K + b * skb + hk * skh, kx * skx + ky * sky + kz * skz, k_valid, D)
    v = _rows(V + b * svb + hk * svh, kx * svx + ky * svy + kz * svz, k_valid, D)
    dk = tl.zeros((TX * TY * TZ, D), tl.float32)
    dv = tl.zeros((TX * TY * TZ, D), tl.float32)
    for g in range(0, KV_GROUP):
        h = hk * KV_GROUP + g
        for m0 in range(0, rows * cols * deps, BLOCK):
            m = m0 + tl.arange(0, BLOCK)
            qi, qj, qk = _box(m, first_x, first_y, first_z, cols, deps)
            q_valid = (m < rows * cols * deps) & (qi < lx) & (qj < ly) & (qk < lz)
            qx, qy, qz = gx + DX * qi, gy + DY * qj, gz + DZ * qk
            sx = _table(TABLES, START, 0, LMAX, tl.where(q_valid, qx, gx))[None, :]
            sy = _table(TABLES, START, 1, LMAX, tl.where(q_valid, qy, gy))[None, :]
            sz = _table(TABLES, START, 2, LMAX, tl.where(q_valid, qz, gz))[None, :]
            q = _rows(Q + b * sqb + h * sqh, qx * sqx + qy * sqy + qz * sqz, q_valid, D)
            do = _rows(DO + b * sob + h * soh, qx * sox + qy * soy + qz * soz, q_valid, D)
            row = (((b * X + qx) * Y + qy) * Z + qz) * H + h
            lse2 = tl.load(LSE + row, mask=q_valid, other=0.0) * LOG2E_C
            delta = tl.load(DELTA + row, mask=q_valid, other=0.0)
            seen = _sees(qi[None, :], qj[None, :], qk[None, :], sx, sy, sz, ki[:, None], kj[:, None], kk[:, None],
                         KX, KY, KZ, CX, CY, CZ) & q_valid[None, :] & k_valid[:, None]
            # transposed scores [keys, queries]
            p = tl.where(seen, tl.exp2(_dot(k, tl.trans(q), PRECISION) * qk_scale - lse2[None, :]), 0.0)
            dv += _dot(_to(p, dtype), do, PRECISION)
            ds = p * (_dot(v, tl.trans(do), PRECISION) - delta[None, :])
            dk += _dot(_to(ds, dtype), q, PRECISION)

    d = tl.arange(0, D)
    dk_rows = DK + b * sdkb + hk * sdkh + (kx * sdkx + ky * sdky + kz * sdkz)[:, None] + d[None, :]
    tl.store(dk_rows, _to(dk * scale, DK.dtype.element_ty), mask=k_valid[:, None])
    dv_rows = DV + b * sdvb + hk * sdvh + (kx * sdvx + ky * sdvy + kz * sdvz)[:, None] + d[None, :]
    tl.store(dv_rows, _to(dv, DV.dtype.element_ty), mask=k_valid[:, None])


@triton.jit
def _na_bwd_extra_kernel(
    Q, EK, EV, DO, LSE, DELTA, DK_PART, DV_PART,
    sqb, sqx, sqy, sqz, sqh, sob, sox, soy, soz, soh, seb, sen, seh, sfb, sfn, sfh,
    X, Y, Z, H, KV_GROUP, NE, B, queries_per_split, qk_scale,
    D: tl.constexpr, PRECISION: tl.constexpr, BLOCK_E: tl.constexpr, BLOCK_M: tl.constexpr,
):
    """Partial dk and dv of a block of additional keys of one (batch, key/value head), summed over the
    queries of one split (a range of map positions, every query head of the group); written as fp32
    ``[split, B, NE, H_kv, D]`` for the host to add."""
    H_KV = H // KV_GROUP
    bh = tl.program_id(0)
    b = (bh // H_KV).to(tl.int64)
    hk = bh % H_KV
    e = tl.program_id(1) * BLOCK_E + tl.arange(0, BLOCK_E)
    e_valid = e < NE
    split = tl.program_id(2)
    dtype = Q.dtype.element_ty
    k = _rows(EK + b * seb + hk * seh, e * sen, e_valid, D)
    v = _rows(EV + b * sfb + hk * sfh, e * sfn, e_valid, D)
    dk = tl.zeros((BLOCK_E, D), tl.float32)
    dv = tl.zeros((BLOCK_E, D), tl.float32)
    n_map = X * Y * Z
    first = split * queries_per_split
    last = tl.minimum(first + queries_per_split, n_map)
    for g in range(0, KV_GROUP):
        h = hk * KV_GROUP + g
        for m0 in range(first, last, BLOCK_M):
            m = m0 + tl.arange(0, BLOCK_M)
            q_valid = m < last
            qx, qy, qz = m // (Y * Z), (m // Z) % Y, m % Z
            q = _rows(Q + b * sqb + h * sqh, qx * sqx + qy * sqy + qz * sqz, q_valid, D)
            do = _rows(DO + b * sob + h * soh, qx * sox + qy * soy + qz * soz, q_valid, D)
            row = (b * n_map + m) * H + h
            lse2 = tl.load(LSE + row, mask=q_valid, other=0.0) * LOG2E_C
            delta = tl.load(DELTA + row, mask=q_valid, other=0.0)
            seen = e_valid[:, None] & q_valid[None, :]
            p = tl.where(seen, tl.exp2(_dot(k, tl.trans(q), PRECISION) * qk_scale - lse2[None, :]), 0.0)
            dv += _dot(_to(p, dtype), do, PRECISION)
            ds = p * (_dot(v, tl.trans(do), PRECISION) - delta[None, :])
            dk += _dot(_to(ds, dtype), q, PRECISION)
    d = tl.arange(0, D)
    part = (((split * B + b) * NE + e) * H_KV + hk) * D
    tl.store(DK_PART + part[:, None] + d[None, :], dk, mask=e_valid[:, None])
    tl.store(DV_PART + part[:, None] + d[None, :], dv, mask=e_valid[:, None])


def _config(tile) -> triton.Config:
    tx, ty, tz, block, warps, stages = tile
    return triton.Config({"TX": tx, "TY": ty, "TZ": tz, "BLOCK": block}, num_warps=warps, num_stages=stages)


def configs(rank: int) -> list[triton.Config]:
    """The tiles a kernel of this rank autotunes over (one, and small, under the interpreter)."""
    return [_config(INTERPRETER_TILES[rank])] if INTERPRET else [_config(tile) for tile in TILES[rank]]


def _autotuned(kernel, rank: int):
    return cached_launch(triton.autotune(configs=configs(rank), key=["D", "KX", "KY", "KZ", "CX", "CY", "CZ", "PRECISION"])(kernel))


# One autotuned kernel per rank (each rank's tiles), built from the same source.
FORWARD = {rank: _autotuned(_na_fwd_kernel, rank) for rank in TILES}
BACKWARD_DQ = {rank: _autotuned(_na_bwd_dq_kernel, rank) for rank in TILES}
BACKWARD_DKDV = {rank: _autotuned(_na_bwd_dkdv_kernel, rank) for rank in TILES}
backward_extra = cached_launch(_na_bwd_extra_kernel)
