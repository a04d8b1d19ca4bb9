"""Triton kernels of the PGM loss (imported only where triton is installed).

``_count_kernel`` counts the pairs per tile from the masks alone (2 bytes a pixel), so the main
kernel knows each direction's normaliser before it runs. ``_loss_grad_kernel`` then reads each
input once per tile (neighbours come from the same or adjacent tiles through the cache) and writes,
in the same pass, each tile's weighted residual sum and the final gradient w.r.t. ``pred``. A pixel
takes part in four pairs (left, right, up, down); the program that owns the pixel evaluates all four,
so every gradient entry is written once, by one program, without atomics. Each pair's residual is
counted by the program of its left/upper pixel only.
"""

from __future__ import annotations

import triton
import triton.language as tl

from .._launch import cached_launch


@triton.jit
def _usable(valid_ptr, edge_ptr, pix, inside, HAS_EDGE: tl.constexpr):
    ok = tl.load(valid_ptr + pix, mask=inside, other=0) != 0
    if HAS_EDGE:
        ok = ok & (tl.load(edge_ptr + pix, mask=inside, other=1) == 0)
    return ok


@triton.jit
def _point(ptr, pix, inside):
    x = tl.load(ptr + pix * 3, mask=inside, other=1.0).to(tl.float32)
    y = tl.load(ptr + pix * 3 + 1, mask=inside, other=1.0).to(tl.float32)
    z = tl.load(ptr + pix * 3 + 2, mask=inside, other=1.0).to(tl.float32)
    return x, y, z


@triton.jit
def _pair(pa, pb, ga, gb, counted, weight, eps):
    """One pair's weighted residual and gradient pieces.

    Returns ``(residual, v, t_a, t_b)``: the pair adds ``-v`` to a's gradient and ``+v`` to b's,
    plus ``t_a`` / ``t_b`` to their z (the path through the denominator, split like
    ``torch.minimum`` at ties and cut like ``clamp_min`` below eps). Zero where the pair does not count.
    """
    pax, pay, paz = pa
    pbx, pby, pbz = pb
    gax, gay, gaz = ga
    gbx, gby, gbz = gb
    nearest = tl.minimum(paz, pbz)
    scale = tl.maximum(nearest, eps)
    dx = (pbx - pax) / scale
    dy = (pby - pay) / scale
    dz = (pbz - paz) / scale
    gt_scale = tl.maximum(tl.minimum(gaz, gbz), eps)
    rx = dx - (gbx - gax) / gt_scale
    ry = dy - (gby - gay) / gt_scale
    rz = dz - (gbz - gaz) / gt_scale
    norm = tl.sqrt(rx * rx + ry * ry + rz * rz)
    residual = tl.where(counted, norm * weight, 0.0)
    moving = counted & (norm > 0)
    inv = weight / (tl.where(moving, norm, 1.0) * scale)
    vx = tl.where(moving, rx * inv, 0.0)
    vy = tl.where(moving, ry * inv, 0.0)
    vz = tl.where(moving, rz * inv, 0.0)
    d_scale = tl.where(moving & (nearest >= eps), -(vx * dx + vy * dy + vz * dz), 0.0)
    share_a = tl.where(paz < pbz, 1.0, tl.where(paz == pbz, 0.5, 0.0))
    return residual, (vx, vy, vz), d_scale * share_a, d_scale * (1.0 - share_a)


@triton.jit
def _tile(H, W, n_tiles_w, BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr):
    tile = tl.program_id(0)
    rows = (tile // n_tiles_w) * BLOCK_H + tl.arange(0, BLOCK_H)[:, None]
    cols = (tile % n_tiles_w) * BLOCK_W + tl.arange(0, BLOCK_W)[None, :]
    return rows, cols, (rows < H) & (cols < W)


@cached_launch
@triton.jit
def _count_kernel(
    valid_ptr, edge_ptr, counts_ptr, H, W, n_tiles_w,
    HAS_EDGE: tl.constexpr, BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr,
):
    rows, cols, inside = _tile(H, W, n_tiles_w, BLOCK_H, BLOCK_W)
    sample = tl.program_id(1)
    offset = sample.to(tl.int64) * H * W
    valid_ptr += offset
    edge_ptr += offset
    pix = rows * W + cols
    here = _usable(valid_ptr, edge_ptr, pix, inside, HAS_EDGE)
    right = _usable(valid_ptr, edge_ptr, pix + 1, inside & (cols + 1 < W), HAS_EDGE)
    down = _usable(valid_ptr, edge_ptr, pix + W, inside & (rows + 1 < H), HAS_EDGE)
    out = counts_ptr + (sample * tl.num_programs(0) + tl.program_id(0)) * 2
    tl.store(out, tl.sum(tl.sum((here & right).to(tl.int32), 1), 0))
    tl.store(out + 1, tl.sum(tl.sum((here & down).to(tl.int32), 1), 0))


@triton.jit
def _direction_weights(counts_ptr, sample, B, PER_SAMPLE: tl.constexpr, BLOCK_B: tl.constexpr):
    """1 / (2 * pairs) per direction: the per-direction mean and the average of the two directions."""
    if PER_SAMPLE:
        count_x = tl.load(counts_ptr + sample * 2)
        count_y = tl.load(counts_ptr + sample * 2 + 1)
    else:
        batch = tl.arange(0, BLOCK_B)
        count_x = tl.sum(tl.load(counts_ptr + batch * 2, mask=batch < B, other=0), 0)
        count_y = tl.sum(tl.load(counts_ptr + batch * 2 + 1, mask=batch < B, other=0), 0)
    weight_x = 0.5 / tl.maximum(count_x, 1).to(tl.float32)
    weight_y = 0.5 / tl.maximum(count_y, 1).to(tl.float32)
    return weight_x, weight_y


@cached_launch
@triton.jit
def _loss_grad_kernel(
    pred_ptr, gt_ptr, valid_ptr, edge_ptr, counts_ptr, partial_ptr, grad_ptr,
    B, H, W, n_tiles_w, eps,
    HAS_EDGE: tl.constexpr, PER_SAMPLE: tl.constexpr, COMPUTE_GRAD: tl.constexpr,
    BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr, BLOCK_B: tl.constexpr,
):
    rows, cols, inside = _tile(H, W, n_tiles_w, BLOCK_H, BLOCK_W)
    sample = tl.program_id(1)
    weight_x, weight_y = _direction_weights(counts_ptr, sample, B, PER_SAMPLE, BLOCK_B)
    offset = sample.to(tl.int64) * H * W
    pred_ptr += offset * 3
    gt_ptr += offset * 3
    grad_ptr += offset * 3
    valid_ptr += offset
    edge_ptr += offset
    pix = rows * W + cols

    has_right = inside & (cols + 1 < W)
    has_down = inside & (rows + 1 < H)
    has_left = inside & (cols >= 1)
    has_up = inside & (rows >= 1)
    here = _usable(valid_ptr, edge_ptr, pix, inside, HAS_EDGE)
    p, g = _point(pred_ptr, pix, inside), _point(gt_ptr, pix, inside)

    # Pairs this pixel starts (it is endpoint a): their residuals are this tile's.
    right_res, right_v, right_ta, _ = _pair(
        p, _point(pred_ptr, pix + 1, has_right), g, _point(gt_ptr, pix + 1, has_right),
        here & _usable(valid_ptr, edge_ptr, pix + 1, has_right, HAS_EDGE), weight_x, eps)
    down_res, down_v, down_ta, _ = _pair(
        p, _point(pred_ptr, pix + W, has_down), g, _point(gt_ptr, pix + W, has_down),
        here & _usable(valid_ptr, edge_ptr, pix + W, has_down, HAS_EDGE), weight_y, eps)
    tl.store(partial_ptr + sample * tl.num_programs(0) + tl.program_id(0), tl.sum(tl.sum(right_res + down_res, 1), 0))

    if COMPUTE_GRAD:
        # Pairs this pixel ends (endpoint b): recomputed here so the pixel's gradient has one writer.
        _, left_v, _, left_tb = _pair(
            _point(pred_ptr, pix - 1, has_left), p, _point(gt_ptr, pix - 1, has_left), g,
            here & _usable(valid_ptr, edge_ptr, pix - 1, has_left, HAS_EDGE), weight_x, eps)
        _, up_v, _, up_tb = _pair(
            _point(pred_ptr, pix - W, has_up), p, _point(gt_ptr, pix - W, has_up), g,
            here & _usable(valid_ptr, edge_ptr, pix - W, has_up, HAS_EDGE), weight_y, eps)
        grad_x = left_v[0] + up_v[0] - right_v[0] - down_v[0]
        grad_y = left_v[1] + up_v[1] - right_v[1] - down_v[1]
        grad_z = left_v[2] + up_v[2] - right_v[2] - down_v[2] + right_ta + down_ta + left_tb + up_tb
        tl.store(grad_ptr + pix * 3, grad_x, mask=inside)
        tl.store(grad_ptr + pix * 3 + 1, grad_y, mask=inside)
        tl.store(grad_ptr + pix * 3 + 2, grad_z, mask=inside)
