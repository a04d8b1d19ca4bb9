"""Triton kernels of NATTEN 0.17's unfused neighborhood-attention ops, forward and backward, every rank.

Every map is seen as 3-D: a rank-1 or rank-2 op pads leading axes of length 1 with kernel 1, on which
the window rule leaves every query its own single key. Tensors are ``[B, H, X, Y, Z, C]`` through their
strides (channels contiguous); the attention weights ``W`` are contiguous ``[B, H, N, K + n]``,
``N = X Y Z`` queries in row-major order, ``K = KX KY KZ`` window slots (row-major over the axes' slots)
then the ``n`` additional slots. The window rule is NATTEN 0.17's naive kernels' (``reference.py``).

The ops are products of the ``N x (K + n)`` weights with rows of a ``[.., D]`` tensor, so five kernels
carry all of them, each gathering the rows it needs by window arithmetic:

* ``window_dot``: ``OUT[m, c] = A[m] . R[key(m, c)]`` (+ bias), masked slots ``-inf`` or 0, additional
  columns against ``E``: qk's forward (A = query, R = key) and av's ``d attn`` (A = d out, R = value);
* ``window_sum``: ``OUT[m] = sum_c W[m, c] R[key(m, c)]`` (+ additional columns times ``E``): av's
  forward (W = attn, R = value) and qk's ``d query`` (W = d attn, R = key);
* ``inverse_sum``: ``OUT[j] = sum over (m, c) with key(m, c) = j of W[m, c] A[m]``, key-centric, each key
  visiting the ``(2k - 1)`` candidate queries per axis that may see it: qk's ``d key`` and av's ``d value``;
* ``extra_sum``: ``OUT[t] = sum_m W[m, K + t] A[m]``: the additional keys' and values' gradients;
* ``bias_grad``: per block of queries, ``sum_m W[m, slot(m, r)]`` for every bias offset ``r`` (one slot
  per query at most); the host sums the blocks and the batch.

No atomics: every output element is summed by one program, in a fixed order. The queries of a block
are consecutive in row-major order, so their windows overlap and the gathered rows are cache hits; the
ops are bound by the attention tensor they read or write. Products run as fp32 FMAs (no tensor cores).
"""

from __future__ import annotations

import triton
import triton.language as tl

from .._launch import cached_launch
from .._triton_math import INTERPRET, to_dtype as _to

# (rows, columns, channels, num_warps) of the three autotuned kernels: rows of queries (keys for
# inverse_sum), columns of slots (candidate queries), channels of D per step. 3-D products of
# rows x columns x channels live in registers: at most 8192 elements a program.
DOT_TILES = [(16, 16, 32, 4), (32, 16, 16, 4), (16, 32, 16, 4)]
SUM_TILES = [(16, 16, 32, 4), (32, 8, 32, 4), (16, 8, 64, 4)]
INTERPRETER_TILE = (64, 64, 32, 4)  # few programs: the interpreter pays per operation
# The two small reductions run one tile: (additional tokens, queries, channels) and (queries, bias offsets).
EXTRA_TILE = (16, 32, 16)
BIAS_TILE = (32, 32)


def _config(tile) -> triton.Config:
    rows, columns, channels, warps = tile
    return triton.Config({"BM": rows, "BS": columns, "BD": channels}, num_warps=warps)


def _configs(tiles) -> list[triton.Config]:
    """The autotuning space; the interpreter gets one config so CPU tests are quick."""
    return [_config(tile) for tile in ([INTERPRETER_TILE] if INTERPRET else tiles)]


# ----------------------------------------------------------------------------------------------
# Window geometry
# ----------------------------------------------------------------------------------------------


@triton.jit
def _axis(i, L, DIL, K: tl.constexpr, CAUSAL: tl.constexpr):
    """(dilation group, in-group index, window start in group coordinates, group length) of positions i."""
    g = i % DIL
    local = i // DIL
    length = (L - g + DIL - 1) // DIL
    if CAUSAL:
        start = tl.maximum(local - K + 1, 0)
    else:
        start = tl.minimum(tl.maximum(local - K // 2, 0), length - K)
    return g, local, start, length


@triton.jit
def _slot(i, j, L, DIL, K: tl.constexpr, CAUSAL: tl.constexpr):
    """Slot j of query i on one axis: the key's position, whether it is a key, its bias offset."""
    g, local, start, _ = _axis(i, L, DIL, K, CAUSAL)
    key = start + j
    if CAUSAL:
        ok = key <= local
    else:
        ok = key >= 0
    return g + DIL * key, ok, key - local + (K - 1)


@triton.jit
def _coords(m, Y, Z):
    """Row-major (x, y, z) of flat positions m on an X x Y x Z map (works for slots with Y, Z = KY, KZ)."""
    return m // (Y * Z), (m // Z) % Y, m % Z


@triton.jit
def _neighbour(m, c, X, Y, Z, DX, DY, DZ, KX: tl.constexpr, KY: tl.constexpr, KZ: tl.constexpr,
               CX: tl.constexpr, CY: tl.constexpr, CZ: tl.constexpr):
    """Key (x, y, z), validity and flat bias index of slot c of query m (broadcast shapes)."""
    x, y, z = _coords(m, Y, Z)
    jx, jy, jz = _coords(c, KY, KZ)
    kx, okx, rx = _slot(x, jx, X, DX, KX, CX)
    ky, oky, ry = _slot(y, jy, Y, DY, KY, CY)
    kz, okz, rz = _slot(z, jz, Z, DZ, KZ, CZ)
    return kx, ky, kz, okx & oky & okz, (rx * (2 * KY - 1) + ry) * (2 * KZ - 1) + rz


@triton.jit
def _candidate(j, c, L, DIL, K: tl.constexpr, CAUSAL: tl.constexpr):
    """Candidate c (0 .. 2K - 2) of the queries that may see key j on one axis: the query's position,
    the slot that holds j in its window, and whether it does."""
    g, key, _, length = _axis(j, L, DIL, K, CAUSAL)
    local = key + c - (K - 1)
    _, _, start, _ = _axis(g + DIL * local, L, DIL, K, CAUSAL)
    slot = key - start
    ok = (local >= 0) & (local < length) & (slot >= 0) & (slot < K)
    if CAUSAL:
        ok = ok & (key <= local)
    return g + DIL * local, slot, ok


@triton.jit
def _batch_head(bh, H):
    return (bh // H).to(tl.int64), (bh % H).to(tl.int64)


@triton.jit
def _weight_rows(m, N, C):
    """Offsets (int64) of the weight rows of flat positions m in this program's (batch, head)."""
    return (tl.program_id(2).to(tl.int64) * N + m) * C


@triton.jit
def _rows_and_channels(N, D, BM: tl.constexpr, BD: tl.constexpr):
    """This program's BM rows (queries or keys) and BD channels of D, with their masks."""
    m = tl.program_id(0) * BM + tl.arange(0, BM)
    d = tl.program_id(1) * BD + tl.arange(0, BD)
    return m, d, m < N, d < D


@triton.jit
def _store_map(OUT, b, h, sob, soh, sox, soy, soz, m, Y, Z, d, value, mask):
    """value [rows, channels] into the rows m (flat map positions) of a [B, H, X, Y, Z, D] tensor."""
    x, y, z = _coords(m, Y, Z)
    rows = OUT + b * sob + h * soh + x * sox + y * soy + z * soz
    tl.store(rows[:, None] + d[None, :], _to(value, OUT.dtype.element_ty), mask=mask)


# ----------------------------------------------------------------------------------------------
# Kernels
# ----------------------------------------------------------------------------------------------


@triton.jit
def _window_dot_kernel(
    A, R, BIAS, E, OUT,
    sab, sah, sax, say, saz, srb, srh, srx, sry, srz, seb, seh, sen,
    X, Y, Z, DX, DY, DZ, H, N_EXTRA, D,
    KX: tl.constexpr, KY: tl.constexpr, KZ: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
    CZ: tl.constexpr, HAS_BIAS: tl.constexpr, MASK_NEG_INF: tl.constexpr,
    BM: tl.constexpr, BS: tl.constexpr, BD: tl.constexpr,
):
    b, h = _batch_head(tl.program_id(2), H)
    N = X * Y * Z
    K: tl.constexpr = KX * KY * KZ
    C = K + N_EXTRA
    m = tl.program_id(0) * BM + tl.arange(0, BM)
    c = tl.program_id(1) * BS + tl.arange(0, BS)
    m_ok = m < N
    x, y, z = _coords(m, Y, Z)
    kx, ky, kz, valid, rel = _neighbour(m[:, None], c[None, :], X, Y, Z, DX, DY, DZ, KX, KY, KZ, CX, CY, CZ)
    window = m_ok[:, None] & (c[None, :] < K)
    keys = window & valid
    extra = (c >= K) & (c < C)

    a_rows = A + b * sab + h * sah + x * sax + y * say + z * saz
    r_rows = R + b * srb + h * srh + kx * srx + ky * sry + kz * srz
    e_rows = E + b * seb + h * seh + (c - K) * sen
    acc = tl.zeros((BM, BS), tl.float32)
    for d0 in range(0, D, BD):
        d = d0 + tl.arange(0, BD)
        d_ok = d < D
        a = tl.load(a_rows[:, None] + d[None, :], mask=m_ok[:, None] & d_ok[None, :], other=0.0).to(tl.float32)
        r = tl.load(r_rows[:, :, None] + d[None, None, :], mask=keys[:, :, None] & d_ok[None, None, :], other=0.0)
        e = tl.load(e_rows[:, None] + d[None, :], mask=extra[:, None] & d_ok[None, :], other=0.0)
        acc += tl.sum(a[:, None, :] * (r.to(tl.float32) + e.to(tl.float32)[None, :, :]), 2)
    if HAS_BIAS:
        acc += tl.load(BIAS + h * (2 * KX - 1) * (2 * KY - 1) * (2 * KZ - 1) + rel, mask=keys, other=0.0).to(tl.float32)
    if MASK_NEG_INF:
        masked = float("-inf")
    else:
        masked = 0.0
    acc = tl.where(window & ~valid, masked, acc)
    rows = _weight_rows(m, N, C)
    tl.store(OUT + rows[:, None] + c[None, :], _to(acc, OUT.dtype.element_ty), mask=m_ok[:, None] & (c < C)[None, :])


@triton.jit
def _window_sum_kernel(
    W, R, E, OUT,
    srb, srh, srx, sry, srz, seb, seh, sen, sob, soh, sox, soy, soz,
    X, Y, Z, DX, DY, DZ, H, N_EXTRA, D,
    KX: tl.constexpr, KY: tl.constexpr, KZ: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
    CZ: tl.constexpr, BM: tl.constexpr, BS: tl.constexpr, BD: tl.constexpr,
):
    b, h = _batch_head(tl.program_id(2), H)
    N = X * Y * Z
    K: tl.constexpr = KX * KY * KZ
    C = K + N_EXTRA
    m, d, m_ok, d_ok = _rows_and_channels(N, D, BM, BD)
    w_rows = W + _weight_rows(m, N, C)
    acc = tl.zeros((BM, BD), tl.float32)
    for c0 in range(0, C, BS):
        c = c0 + tl.arange(0, BS)
        kx, ky, kz, valid, _ = _neighbour(m[:, None], c[None, :], X, Y, Z, DX, DY, DZ, KX, KY, KZ, CX, CY, CZ)
        keys = m_ok[:, None] & (c[None, :] < K) & valid
        extra = (c >= K) & (c < C)
        # Masked slots are never read: whatever they hold (qk's -inf) weighs nothing.
        w = tl.load(w_rows[:, None] + c[None, :], mask=keys | (m_ok[:, None] & extra[None, :]), other=0.0)
        r_rows = R + b * srb + h * srh + kx * srx + ky * sry + kz * srz
        r = tl.load(r_rows[:, :, None] + d[None, None, :], mask=keys[:, :, None] & d_ok[None, None, :], other=0.0)
        e_rows = E + b * seb + h * seh + (c - K) * sen
        e = tl.load(e_rows[:, None] + d[None, :], mask=extra[:, None] & d_ok[None, :], other=0.0)
        acc += tl.sum(w.to(tl.float32)[:, :, None] * (r.to(tl.float32) + e.to(tl.float32)[None, :, :]), 1)
    _store_map(OUT, b, h, sob, soh, sox, soy, soz, m, Y, Z, d, acc, m_ok[:, None] & d_ok[None, :])


@triton.jit
def _inverse_sum_kernel(
    W, A, OUT,
    sab, sah, sax, say, saz, sob, soh, sox, soy, soz,
    X, Y, Z, DX, DY, DZ, H, N_EXTRA, D,
    KX: tl.constexpr, KY: tl.constexpr, KZ: tl.constexpr, CX: tl.constexpr, CY: tl.constexpr,
    CZ: tl.constexpr, BM: tl.constexpr, BS: tl.constexpr, BD: tl.constexpr,
):
    """BM keys per program, BS candidate queries per step."""
    b, h = _batch_head(tl.program_id(2), H)
    N = X * Y * Z
    K: tl.constexpr = KX * KY * KZ
    C = K + N_EXTRA
    QY: tl.constexpr = 2 * KY - 1
    QZ: tl.constexpr = 2 * KZ - 1
    CANDIDATES: tl.constexpr = (2 * KX - 1) * QY * QZ
    j, d, j_ok, d_ok = _rows_and_channels(N, D, BM, BD)
    jx, jy, jz = _coords(j, Y, Z)
    acc = tl.zeros((BM, BD), tl.float32)
    for c0 in range(0, CANDIDATES, BS):
        cand = c0 + tl.arange(0, BS)
        cx, cy, cz = _coords(cand, QY, QZ)
        qx, sx, okx = _candidate(jx[:, None], cx[None, :], X, DX, KX, CX)
        qy, sy, oky = _candidate(jy[:, None], cy[None, :], Y, DY, KY, CY)
        qz, sz, okz = _candidate(jz[:, None], cz[None, :], Z, DZ, KZ, CZ)
        ok = j_ok[:, None] & (cand < CANDIDATES)[None, :] & okx & oky & okz
        m = (qx * Y + qy) * Z + qz
        slot = (sx * KY + sy) * KZ + sz
        w = tl.load(W + _weight_rows(m, N, C) + slot, mask=ok, other=0.0)
        a_rows = A + b * sab + h * sah + qx * sax + qy * say + qz * saz
        a = tl.load(a_rows[:, :, None] + d[None, None, :], mask=ok[:, :, None] & d_ok[None, None, :], other=0.0)
        acc += tl.sum(w.to(tl.float32)[:, :, None] * a.to(tl.float32), 1)
    _store_map(OUT, b, h, sob, soh, sox, soy, soz, j, Y, Z, d, acc, j_ok[:, None] & d_ok[None, :])


@triton.jit
def _extra_sum_kernel(
    W, A, OUT,
    sab, sah, sax, say, saz, sob, soh, son,
    X, Y, Z, H, N_EXTRA, D, K,
    BN: tl.constexpr, BM: tl.constexpr, BD: tl.constexpr,
):
    """OUT[t] = sum over every query m of W[m, K + t] A[m]: BN additional tokens per program."""
    b, h = _batch_head(tl.program_id(2), H)
    N = X * Y * Z
    C = K + N_EXTRA
    t, d, t_ok, d_ok = _rows_and_channels(N_EXTRA, D, BN, BD)
    acc = tl.zeros((BN, BD), tl.float32)
    for m0 in range(0, N, BM):
        m = m0 + tl.arange(0, BM)
        m_ok = m < N
        rows = _weight_rows(m, N, C) + K
        w = tl.load(W + rows[:, None] + t[None, :], mask=m_ok[:, None] & t_ok[None, :], other=0.0)
        x, y, z = _coords(m, Y, Z)
        a_rows = A + b * sab + h * sah + x * sax + y * say + z * saz
        a = tl.load(a_rows[:, None] + d[None, :], mask=m_ok[:, None] & d_ok[None, :], other=0.0)
        acc += tl.sum(w.to(tl.float32)[:, :, None] * a.to(tl.float32)[:, None, :], 0)
    o_rows = OUT + b * sob + h * soh + t * son
    tl.store(o_rows[:, None] + d[None, :], _to(acc, OUT.dtype.element_ty), mask=t_ok[:, None] & d_ok[None, :])


@triton.jit
def _bias_grad_kernel(
    W, PART, X, Y, Z, DX, DY, DZ, N_EXTRA, SPAN,
    KX: tl.constexpr, KY: tl.constexpr, KZ: tl.constexpr, BM: tl.constexpr, BR: tl.constexpr,
):
    """PART[block, b * H + h, r] = sum over the SPAN queries of this block of W[m, slot(m, r)] (non-causal)."""
    N = X * Y * Z
    K: tl.constexpr = KX * KY * KZ
    C = K + N_EXTRA
    RY: tl.constexpr = 2 * KY - 1
    RZ: tl.constexpr = 2 * KZ - 1
    OFFSETS: tl.constexpr = (2 * KX - 1) * RY * RZ
    r = tl.program_id(1) * BR + tl.arange(0, BR)
    r_ok = r < OFFSETS
    rx, ry, rz = _coords(r, RY, RZ)
    total = tl.zeros((BR,), tl.float32)
    for m0 in range(tl.program_id(0) * SPAN, tl.minimum(tl.program_id(0) * SPAN + SPAN, N), BM):
        m = m0 + tl.arange(0, BM)
        m_ok = m < N
        x, y, z = _coords(m, Y, Z)
        _, lx, s_x, _ = _axis(x, X, DX, KX, False)
        _, ly, s_y, _ = _axis(y, Y, DY, KY, False)
        _, lz, s_z, _ = _axis(z, Z, DZ, KZ, False)
        # The slot whose key sits at offset r - (k - 1) from the query, per axis.
        jx = rx[None, :] - (KX - 1) + (lx - s_x)[:, None]
        jy = ry[None, :] - (KY - 1) + (ly - s_y)[:, None]
        jz = rz[None, :] - (KZ - 1) + (lz - s_z)[:, None]
        ok = (jx >= 0) & (jx < KX) & (jy >= 0) & (jy < KY) & (jz >= 0) & (jz < KZ)
        ok = ok & m_ok[:, None] & r_ok[None, :]
        rows = _weight_rows(m, N, C)
        w = tl.load(W + rows[:, None] + (jx * KY + jy) * KZ + jz, mask=ok, other=0.0)
        total += tl.sum(w.to(tl.float32), 0)
    part = (tl.program_id(0).to(tl.int64) * tl.num_programs(2) + tl.program_id(2)) * OFFSETS
    tl.store(PART + part + r, total, mask=r_ok)


KEYS = ["D", "KX", "KY", "KZ"]
window_dot = cached_launch(triton.autotune(configs=_configs(DOT_TILES), key=KEYS)(_window_dot_kernel))
window_sum = cached_launch(triton.autotune(configs=_configs(SUM_TILES), key=KEYS)(_window_sum_kernel))
inverse_sum = cached_launch(triton.autotune(configs=_configs(SUM_TILES), key=KEYS)(_inverse_sum_kernel))
extra_sum = cached_launch(_extra_sum_kernel)
bias_grad = cached_launch(_bias_grad_kernel)
