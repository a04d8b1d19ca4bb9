"""pgm_loss: the torch reference against an explicit float64 loop over eq. (3); every kernel backend
against the reference; masking, NaN handling, reductions, autograd plumbing, errors; occlusion_edges."""

from __future__ import annotations

import math
import random

import pytest
import torch

import surge_ops
from surge_ops import occlusion_edges, pgm_loss
from surge_ops.pgm.op import pgm_forward
from .kernel_checks import poisoned_allocations
from .triton_bounds import bounds_checked, interpreter_builder

KERNELS = ["triton", "cuda"]
ALL_BACKENDS = ["torch", *KERNELS]


def backend_device(backend: str) -> str:
    """Skips when ``backend`` cannot run here; else the device its tensors live on."""
    reason = surge_ops.backends()["pgm"][backend]
    if reason is not None:
        pytest.skip(f"pgm backend {backend!r} unavailable: {reason}")
    if backend == "cuda" or (backend == "triton" and torch.cuda.is_available()):
        return "cuda"
    return "cpu"


def backend_params(names):
    return [pytest.param(n, marks=pytest.mark.cuda) if n == "cuda" else n for n in names]


def random_maps(B, H, W, *, hole_fraction=0.25, dtype=torch.float32, device="cpu", depth_range=(0.5, 4.0)):
    """Smooth-ish random point maps (gt, pred near gt) with random holes in ``valid``."""
    lo, hi = depth_range
    z = lo + (hi - lo) * torch.rand(B, H, W, dtype=torch.float64)
    xy = torch.randn(B, H, W, 2, dtype=torch.float64) * z[..., None]
    gt = torch.cat([xy, z[..., None]], -1)
    pred = gt * (1 + 0.2 * torch.randn(B, H, W, 3, dtype=torch.float64))
    pred[..., 2] = pred[..., 2].abs() + 0.05
    valid = torch.rand(B, H, W) >= hole_fraction
    return pred.to(device, dtype), gt.to(device, dtype), valid.to(device)


def random_edges(B, H, W, device="cpu", fraction=0.15):
    return (torch.rand(B, H, W) < fraction).to(device)


# ---- an independent float64 oracle: eq. (3) as explicit loops over pairs ------------------------


def loop_loss(pred, gt, valid, edge_mask=None, eps=1e-6, reduction="mean"):
    """Eq. (3), one pair at a time; denominators min(z_a, z_b) (clamped at eps) per map."""
    B, H, W, _ = pred.shape
    usable = valid.clone() if edge_mask is None else valid & ~edge_mask
    sums = [[pred.sum() * 0, pred.sum() * 0] for _ in range(B)]  # on the graph even with no pair
    counts = [[0, 0] for _ in range(B)]
    for b in range(B):
        for d, (dh, dw) in enumerate(((0, 1), (1, 0))):
            for h in range(H - dh):
                for w in range(W - dw):
                    if not (usable[b, h, w] and usable[b, h + dh, w + dw]):
                        continue
                    pa, pb = pred[b, h, w], pred[b, h + dh, w + dw]
                    ga, gb = gt[b, h, w], gt[b, h + dh, w + dw]
                    dp = torch.clamp(torch.minimum(pa[2], pb[2]), min=eps)
                    dg = max(min(float(ga[2]), float(gb[2])), eps)
                    sums[b][d] = sums[b][d] + torch.linalg.vector_norm((pb - pa) / dp - (gb - ga) / dg)
                    counts[b][d] += 1
    if reduction == "mean":
        means = [sum(sums[b][d] for b in range(B)) / max(sum(counts[b][d] for b in range(B)), 1) for d in (0, 1)]
        return (means[0] + means[1]) / 2
    return torch.stack([(sums[b][0] / max(counts[b][0], 1) + sums[b][1] / max(counts[b][1], 1)) / 2 for b in range(B)])


def value_and_grad(fn, pred, *args, weights=None, **kwargs):
    """Loss and d(sum(loss * weights))/d pred (random weights check the "none" backward per sample)."""
    pred = pred.detach().clone().requires_grad_(True)
    loss = fn(pred, *args, **kwargs)
    w = torch.ones_like(loss) if weights is None else weights.to(loss)
    (grad,) = torch.autograd.grad((loss * w).sum(), pred)
    return loss.detach(), grad


@pytest.mark.parametrize("reduction", ["mean", "none"])
@pytest.mark.parametrize("with_edges", [False, True])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_reference_matches_loop(reduction, with_edges, dtype):
    rng = random.Random(torch.initial_seed())
    for _ in range(2):
        B, H, W = rng.randint(1, 3), rng.randint(1, 6), rng.randint(1, 7)
        pred, gt, valid = random_maps(B, H, W, dtype=dtype)
        edges = random_edges(B, H, W) if with_edges else None
        weights = torch.rand(B) + 0.5 if reduction == "none" else None
        want, want_grad = value_and_grad(loop_loss, pred.double(), gt.double(), valid, edges, reduction=reduction,
                                         weights=weights)
        got, got_grad = value_and_grad(pgm_loss, pred, gt, valid, edges, reduction=reduction, backend="torch",
                                       weights=weights)
        tol = dict(rtol=1e-10, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(got.double(), want, **tol)
        # A gradient element sums the rounding of differences of neighbouring points over depth: in fp32
        # its error scales with the map's largest gradient, not with its own value (seen 3e-5 of an
        # element, 3.5e-6 of the gradient's norm, over 3000 seeds).
        grad_tol = dict(tol, atol=max(tol["atol"], tol["rtol"] * want_grad.abs().max().item()))
        torch.testing.assert_close(got_grad.double(), want_grad, **grad_tol)


def test_reference_gradcheck():
    pred, gt, valid = random_maps(2, 4, 5, dtype=torch.float64)
    pred.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: pgm_loss(p, gt, valid, reduction="none", backend="torch"), (pred,))


def test_single_row_counts_half_of_horizontal_mean():
    # The pseudo-code's final line stays (loss_dx + loss_dy) / 2 with an empty direction's mean taken as 0.
    pred, gt, valid = random_maps(2, 1, 9, hole_fraction=0.0)
    loss = pgm_loss(pred, gt, valid, backend="torch")
    g = lambda q: (q[:, :, 1:] - q[:, :, :-1]) / torch.minimum(q[:, :, 1:, 2:], q[:, :, :-1, 2:])
    torch.testing.assert_close(loss, (g(pred) - g(gt)).norm(dim=-1).mean() / 2)


# ---- kernels against the reference ---------------------------------------------------------------

SHAPES = [
    (1, 1, 1), (2, 1, 13), (2, 11, 1), (1, 5, 7), (3, 17, 33), (2, 16, 32), (1, 40, 70), (2, 33, 64),
]


def compare_with_reference(backend, device, pred, gt, valid, edges, reduction, *, rtol=1e-5, atol=1e-6,
                           grad_rtol=1e-5):
    """Values within rtol; gradients within grad_rtol of each entry or of the largest entry: a pixel's
    gradient sums four pairs' terms that may cancel, so its own relative error is not bounded."""
    weights = torch.rand(pred.shape[0], device=device) + 0.5 if reduction == "none" else None
    want, want_grad = value_and_grad(pgm_loss, pred, gt, valid, edges, reduction=reduction, backend="torch",
                                     weights=weights)
    with poisoned_allocations():
        got, got_grad = value_and_grad(pgm_loss, pred, gt, valid, edges, reduction=reduction, backend=backend,
                                       weights=weights)
    assert got.shape == want.shape and got.dtype == torch.float32 and got_grad.dtype == pred.dtype
    torch.testing.assert_close(got, want, rtol=rtol, atol=atol)
    grad_atol = grad_rtol * float(want_grad.abs().max()) if want_grad.numel() else 0.0
    torch.testing.assert_close(got_grad, want_grad, rtol=grad_rtol, atol=grad_atol)


@pytest.mark.parametrize("backend", backend_params(KERNELS))
@pytest.mark.parametrize("reduction", ["mean", "none"])
@pytest.mark.parametrize("with_edges", [False, True])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_kernel_matches_reference(backend, reduction, with_edges, shape):
    device = backend_device(backend)
    pred, gt, valid = random_maps(*shape, device=device)
    edges = random_edges(*shape, device=device) if with_edges else None
    compare_with_reference(backend, device, pred, gt, valid, edges, reduction)


@pytest.mark.parametrize("backend", backend_params(KERNELS))
def test_kernel_random_shapes(backend):
    device = backend_device(backend)
    rng = random.Random(torch.initial_seed())
    for _ in range(4):
        shape = (rng.randint(1, 3), rng.randint(1, 50), rng.randint(1, 80))
        pred, gt, valid = random_maps(*shape, hole_fraction=rng.random() * 0.6, device=device)
        edges = random_edges(*shape, device=device) if rng.random() < 0.5 else None
        compare_with_reference(backend, device, pred, gt, valid, edges, rng.choice(["mean", "none"]))


@pytest.mark.parametrize("backend", backend_params(KERNELS))
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_kernel_half_inputs(backend, dtype):
    device = backend_device(backend)
    pred, gt, valid = random_maps(2, 19, 40, dtype=dtype, device=device)
    # Same fp32 arithmetic on the same rounded inputs; the stored gradient is rounded to the input dtype.
    compare_with_reference(backend, device, pred, gt, valid, random_edges(2, 19, 40, device), "mean", grad_rtol=1e-2)


@pytest.mark.parametrize("backend", backend_params(ALL_BACKENDS))
@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_no_counted_pair_gives_zero_loss_and_gradient(backend, reduction):
    device = backend_device(backend)
    pred, gt, _ = random_maps(2, 9, 12, device=device)
    checkerboard = ((torch.arange(9)[:, None] + torch.arange(12)[None]) % 2 == 0).expand(2, 9, 12).to(device)
    for valid in (torch.zeros(2, 9, 12, dtype=torch.bool, device=device), checkerboard):
        loss, grad = value_and_grad(pgm_loss, pred, gt, valid, reduction=reduction, backend=backend)
        assert torch.equal(loss, torch.zeros_like(loss)) and torch.equal(grad, torch.zeros_like(grad))


@pytest.mark.parametrize("backend", backend_params(ALL_BACKENDS))
def test_nan_at_unused_pixels_is_ignored(backend):
    device = backend_device(backend)
    pred, gt, valid = random_maps(2, 14, 37, hole_fraction=0.3, device=device)
    edges = random_edges(2, 14, 37, device)
    want, want_grad = value_and_grad(pgm_loss, pred, gt, valid, edges, reduction="none", backend=backend)
    unused = ~valid | edges
    poison = torch.tensor([math.nan, math.inf, -math.inf], device=device)[torch.randint(0, 3, pred.shape)]
    got, got_grad = value_and_grad(pgm_loss, torch.where(unused[..., None], poison, pred),
                                   torch.where(unused[..., None], poison.flip(-1), gt), valid, edges,
                                   reduction="none", backend=backend)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    torch.testing.assert_close(got_grad, want_grad, rtol=0, atol=0)


@pytest.mark.parametrize("which", ["pred", "gt"])
def test_reference_rejects_nan_in_counted_pair(which):
    pred, gt, valid = random_maps(1, 4, 5, hole_fraction=0.0)
    (pred if which == "pred" else gt)[0, 2, 3, 1] = math.nan
    with pytest.raises(ValueError, match=rf"{which} is not finite at pixel .*\[0, 2, 3\]"):
        pgm_loss(pred, gt, valid, backend="torch")


@pytest.mark.parametrize("backend", backend_params(KERNELS))
def test_kernels_propagate_nan_in_counted_pair(backend):
    device = backend_device(backend)
    pred, gt, valid = random_maps(1, 4, 5, hole_fraction=0.0, device=device)
    pred[0, 2, 3, 0] = math.nan
    assert torch.isnan(pgm_loss(pred, gt, valid, backend=backend))


@pytest.mark.parametrize("backend", backend_params(ALL_BACKENDS))
def test_scale_invariance(backend):
    device = backend_device(backend)
    pred, gt, valid = random_maps(2, 10, 21, device=device)
    scale = 7.25
    loss, grad = value_and_grad(pgm_loss, pred, gt, valid, reduction="none", backend=backend)
    scaled, scaled_grad = value_and_grad(pgm_loss, pred * scale, gt * scale, valid, reduction="none", backend=backend)
    torch.testing.assert_close(scaled, loss, rtol=1e-5, atol=1e-6)
    # a gradient element is a sum of pair terms that can cancel to ~0, so its error is bounded
    # against the largest element (fp32 rounding of the sum), not against its own size
    torch.testing.assert_close(scaled_grad * scale, grad, rtol=1e-4, atol=2e-5 * grad.abs().max().item())
    # each map's differences are divided by its own depth, so either map alone rescaled keeps the loss
    torch.testing.assert_close(pgm_loss(pred * scale, gt, valid, reduction="none", backend=backend), loss,
                               rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(pgm_loss(pred, gt / scale, valid, reduction="none", backend=backend), loss,
                               rtol=1e-5, atol=1e-6)
    # a shift is not a rescaling: it changes the depths that normalise the differences
    shifted = pred.clone()
    shifted[..., 2] += 1.0
    assert not torch.allclose(pgm_loss(shifted, gt, valid, reduction="none", backend=backend), loss, rtol=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("backend", backend_params(KERNELS))
def test_kernels_are_deterministic(backend):
    device = backend_device(backend)
    pred, gt, valid = random_maps(3, 45, 70, device=device)
    first = value_and_grad(pgm_loss, pred, gt, valid, backend=backend)
    second = value_and_grad(pgm_loss, pred, gt, valid, backend=backend)
    assert torch.equal(first[0], second[0]) and torch.equal(first[1], second[1])


@pytest.mark.parametrize("backend", backend_params(KERNELS))
def test_no_grad_forward_matches(backend):
    device = backend_device(backend)
    pred, gt, valid = random_maps(2, 12, 20, device=device)
    with torch.no_grad():
        plain = pgm_loss(pred, gt, valid, reduction="none", backend=backend)
    torch.testing.assert_close(plain, pgm_loss(pred, gt, valid, reduction="none", backend="torch"))


@pytest.mark.parametrize("backend", backend_params(KERNELS))
def test_opcheck(backend):
    device = backend_device(backend)
    pred, gt, valid = random_maps(2, 6, 9, device=device)
    edges = random_edges(2, 6, 9, device)
    for edge_mask, per_sample in ((None, False), (edges, True)):
        torch.library.opcheck(pgm_forward, (pred.requires_grad_(), gt, valid, edge_mask, 1e-6, per_sample, True, backend))


@pytest.mark.slow
def test_compiled_loss_matches_eager():
    pred, gt, valid = random_maps(2, 8, 11)
    edges = random_edges(2, 8, 11)

    def loss_fn(p, g, v, e):
        return 10 * pgm_loss(p, g, v, e, backend="torch") + pgm_loss(p, g, v, reduction="none", backend="torch").sum()

    compiled = torch.compile(loss_fn, fullgraph=True)
    want, want_grad = value_and_grad(loss_fn, pred, gt, valid, edges)
    got, got_grad = value_and_grad(compiled, pred, gt, valid, edges)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_grad, want_grad, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("backend", backend_params(["triton", "cuda"]))
def test_compiled_kernel_loss_matches_eager(backend):
    """torch.compile(fullgraph=True) traces the kernels' custom op (eager calls bypass it); on the CPU
    with aot_eager, which needs no C++ compiler but still traces the fake and autograd registrations."""
    device = backend_device(backend)
    pred, gt, valid = random_maps(2, 8, 11, device=device)
    edges = random_edges(2, 8, 11, device)

    def loss_fn(p, g, v, e):
        return 10 * pgm_loss(p, g, v, e, backend=backend) + pgm_loss(p, g, v, reduction="none", backend=backend).sum()

    torch._dynamo.reset()
    compiled = torch.compile(loss_fn, fullgraph=True, backend="inductor" if device == "cuda" else "aot_eager")
    want, want_grad = value_and_grad(loss_fn, pred, gt, valid, edges)
    got, got_grad = value_and_grad(compiled, pred, gt, valid, edges)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(got_grad, want_grad, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("with_edges", [False, True], ids=["no-edges", "edges"])
def test_triton_stays_in_bounds_and_matches_the_loop(with_edges):
    """The Triton kernels under the interpreter with every load and store checked against their tensor
    arguments, on maps that split both of the 16 x 32 tiles unevenly and a batch that is not a power of
    two (the per-sample sums' block), against the float64 loop."""
    if interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter (the GPU runs the same tiles under -m cuda)")
    backend_device("triton")
    B, H, W = 3, 19, 37
    pred, gt, valid = random_maps(B, H, W)
    edges = random_edges(B, H, W) if with_edges else None
    weights = torch.rand(B) + 0.5
    with bounds_checked():
        got, got_grad = value_and_grad(pgm_loss, pred, gt, valid, edges, reduction="none", backend="triton",
                                       weights=weights)
    want, want_grad = value_and_grad(loop_loss, pred.double(), gt.double(), valid, edges, reduction="none",
                                     weights=weights)
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_grad.double(), want_grad, rtol=1e-5, atol=1e-5 * want_grad.abs().max().item())


def test_pgm_is_listed():
    assert set(surge_ops.backends()["pgm"]) == {"cuda", "triton", "torch"}
    assert surge_ops.backends()["pgm"]["torch"] is None


# ---- bad inputs ---------------------------------------------------------------------------------


def _bad_cases():
    p, g, v = random_maps(1, 3, 4)
    return [
        (dict(pred=p[..., :2]), ValueError, "pred must be a point map"),
        (dict(pred=p[0]), ValueError, "pred must be a point map"),
        (dict(gt=g[:, :2]), ValueError, "gt must have pred's shape"),
        (dict(pred=p.to(torch.int32)), TypeError, "pred must be a floating-point"),
        (dict(gt=g.double()), TypeError, "gt must have pred's dtype torch.float32, got torch.float64"),
        (dict(pred=p.numpy()), TypeError, "pred must be a torch.Tensor"),
        (dict(valid=v.float()), TypeError, "valid must be a bool tensor"),
        (dict(valid=v[:, :2]), ValueError, r"valid must be \[batch, H, W\]"),
        (dict(edge_mask=v.int()), TypeError, "edge_mask must be a bool tensor"),
        (dict(edge_mask=v[..., None]), ValueError, r"edge_mask must be \[batch, H, W\]"),
        (dict(gt=g.requires_grad_()), ValueError, "gt must not require grad"),
        (dict(eps=0.0), ValueError, "eps must be a finite number > 0, got 0.0"),
        (dict(eps="1e-6"), TypeError, "eps must be a number"),
        (dict(reduction="sum"), ValueError, "reduction must be one of"),
        (dict(backend="nope"), ValueError, "unknown backend='nope'"),
    ]


@pytest.mark.parametrize("index", range(len(_bad_cases())))
def test_bad_inputs_raise(index):
    p, g, v = random_maps(1, 3, 4)
    change, error, message = _bad_cases()[index]
    kwargs = dict(pred=p, gt=g, valid=v, edge_mask=None)
    kwargs.update(change)
    with pytest.raises(error, match=message):
        pgm_loss(kwargs.pop("pred"), kwargs.pop("gt"), kwargs.pop("valid"), kwargs.pop("edge_mask"), **kwargs)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.cuda
def test_mixed_devices_raise():
    p, g, v = random_maps(1, 3, 4)
    with pytest.raises(ValueError, match="valid must be on pred's device"):
        pgm_loss(p.cuda(), g.cuda(), v)
    with pytest.raises(ValueError, match="gt must be on pred's device"):
        pgm_loss(p.cuda(), g, v.cuda())


# ---- occlusion_edges ----------------------------------------------------------------------------


def loop_edges(depth, valid, threshold):
    B, H, W = depth.shape
    edges = torch.zeros(B, H, W, dtype=torch.bool)
    for b in range(B):
        for h in range(H):
            for w in range(W):
                for nh, nw in ((h - 1, w), (h + 1, w), (h, w - 1), (h, w + 1)):
                    if 0 <= nh < H and 0 <= nw < W and valid[b, h, w] and valid[b, nh, nw]:
                        za, zb = float(depth[b, h, w]), float(depth[b, nh, nw])
                        edges[b, h, w] |= max(za / zb, zb / za) > threshold
    return edges


@pytest.mark.parametrize("threshold", [1.04, 1.3])
def test_occlusion_edges_match_loop(threshold):
    _, gt, valid = random_maps(2, 7, 9, depth_range=(1.0, 1.5))
    gt[..., 2] = torch.where(torch.rand(2, 7, 9) < 0.2, gt[..., 2] * 3, gt[..., 2])  # occluders
    assert torch.equal(occlusion_edges(gt, valid, threshold), loop_edges(gt[..., 2], valid, threshold))
    assert torch.equal(occlusion_edges(gt[..., 2], valid, threshold), occlusion_edges(gt, valid, threshold))


def test_occlusion_edges_step_and_invalid_neighbours():
    depth = torch.ones(1, 4, 6)
    depth[:, :, 3:] = 2.0  # a step between columns 2 and 3
    valid = torch.ones(1, 4, 6, dtype=torch.bool)
    edges = occlusion_edges(depth, valid)
    assert edges[:, :, 2:4].all() and not edges[:, :, [0, 1, 4, 5]].any()
    valid[:, 1, 3] = False  # an invalid neighbour ends no pair, and is never an edge itself
    depth[:, 1, 3] = math.nan
    edges = occlusion_edges(depth, valid)
    assert not edges[0, 1, 2] and not edges[0, 1, 3] and edges[0, 0, 2] and edges[0, 2, 3]
    # just below / above the default ratio 1.04
    near = torch.tensor([[[1.0, 1.039]]]), torch.tensor([[[1.0, 1.041]]])
    assert not occlusion_edges(near[0], torch.ones(1, 1, 2, dtype=torch.bool)).any()
    assert occlusion_edges(near[1], torch.ones(1, 1, 2, dtype=torch.bool)).all()


def test_occlusion_edges_feed_pgm_loss():
    _, gt, valid = random_maps(1, 12, 12, depth_range=(1.0, 1.02))
    pred = gt.clone()  # a prediction that is right everywhere but misses one depth jump:
    gt[:, :, 6:] *= 2  # columns 6+ move twice as far away (a pure scaling keeps their own gradients)
    edges = occlusion_edges(gt, valid)
    assert edges[:, :, 5:7][valid[:, :, 5:7] & valid[:, :, [6, 5]]].all()
    assert not edges[:, :, :5].any() and not edges[:, :, 7:].any()
    assert pgm_loss(pred, gt, valid, backend="torch") > 1e-2  # the jump's pairs count...
    assert pgm_loss(pred, gt, valid, edges, backend="torch") < 1e-5  # ...unless masked as an edge


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(threshold=1.0), ValueError, r"threshold must be a number in \(1, inf\), got 1.0"),
        (dict(threshold=0.04), ValueError, r"threshold must be a number in \(1, inf\)"),
        (dict(valid="x"), TypeError, "valid must be a bool tensor"),
        (dict(gt=torch.ones(1, 3, 4, 2)), ValueError, "gt must be a point map"),
    ],
)
def test_occlusion_edges_bad_inputs(kwargs, error, message):
    args = dict(gt=torch.ones(1, 3, 4, 3), valid=torch.ones(1, 3, 4, dtype=torch.bool))
    args.update(kwargs)
    with pytest.raises(error, match=message):
        occlusion_edges(**args)


@pytest.mark.skipif(surge_ops.backends()["pgm"]["triton"] is not None, reason="needs the triton backend")
@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_plain_eager_path_matches_the_custom_op(reduction):
    """Eager calls bypass the custom op (autograd through EagerPgm): same loss and gradient. (The
    torch backend is a plain autograd function, so the kernel path is checked with Triton.)"""
    pred, gt, valid = random_maps(2, 7, 9)
    edges = random_edges(2, 7, 9)
    weights = torch.rand(2) if reduction == "none" else None
    eager = pred.clone().requires_grad_()
    loss = pgm_loss(eager, gt, valid, edges, reduction=reduction, backend="triton")
    (loss if weights is None else (loss * weights).sum()).backward()
    op = pred.clone().requires_grad_()
    per_sample, _ = pgm_forward(op, gt, valid, edges, 1e-6, reduction == "none", True, "triton")
    ref = per_sample if reduction == "none" else per_sample.sum()
    (ref if weights is None else (ref * weights).sum()).backward()
    torch.testing.assert_close(loss, ref, rtol=0, atol=0)
    torch.testing.assert_close(eager.grad, op.grad, rtol=0, atol=0)
