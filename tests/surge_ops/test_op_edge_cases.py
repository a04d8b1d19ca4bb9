"""What the ops do at the edges of what they accept: empty batches (with autograd), float64 with
automatic dispatch, LayerNorm parameters of another dtype than qkv, and where a non-finite input
reaches the output in each backend (docs/ops.md, "Non-finite inputs")."""

from __future__ import annotations

import importlib
import warnings

import pytest
import torch

import surge_ops
from surge_ops import na2d, na2d_qknorm_rope, pgm_loss
from surge_ops._checks import neighborhood

from .na2d_oracle import axis_mask

na2d_dispatcher = importlib.import_module("surge_ops.na2d.op").dispatcher
TRITON = surge_ops.backends()["na2d"]["triton"] is None
NATTEN = surge_ops.backends()["na2d"]["natten"] is None
needs_triton = pytest.mark.skipif(not TRITON, reason="needs the triton backend (a GPU or TRITON_INTERPRET=1)")
needs_natten = pytest.mark.skipif(not NATTEN, reason="needs natten")


def quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # natten's flex attention warns on every CPU call
        return fn(*args, **kwargs)


# ---- empty batch: an empty result of the right shape, and empty (or zero) gradients -------------------


@pytest.mark.parametrize("backend", [None, "torch", pytest.param("triton", marks=needs_triton),
                                     pytest.param("natten", marks=needs_natten)])
def test_na2d_empty_batch(backend):
    q, k, v = (torch.randn(0, 6, 7, 2, 8, requires_grad=True) for _ in range(3))
    out = na2d(q, k, v, 3, backend=backend)
    assert out.shape == q.shape and out.dtype == q.dtype
    out.sum().backward()
    assert all(t.grad is not None and t.grad.shape == t.shape for t in (q, k, v))


@pytest.mark.parametrize("backend", [None, "torch", pytest.param("triton", marks=needs_triton)])
def test_na2d_qknorm_rope_empty_batch(backend):
    qkv = torch.randn(0, 6, 7, 3 * 2 * 8, requires_grad=True)
    params = [torch.randn(8, requires_grad=True) for _ in range(4)]
    out = na2d_qknorm_rope(qkv, *params, heads=2, kernel_size=3, backend=backend)
    assert out.shape == (0, 6, 7, 16)
    out.sum().backward()
    assert qkv.grad.shape == qkv.shape
    assert all(torch.equal(p.grad, torch.zeros(8)) for p in params)  # no sample, no gradient


@pytest.mark.parametrize("reduction", ["mean", "none"])
@pytest.mark.parametrize("backend", [None, "torch", pytest.param("triton", marks=needs_triton)])
def test_pgm_loss_empty_batch(backend, reduction):
    pred = (torch.rand(0, 4, 5, 3) + 1).requires_grad_()
    loss = pgm_loss(pred, torch.rand(0, 4, 5, 3) + 1, torch.ones(0, 4, 5, dtype=torch.bool),
                    reduction=reduction, backend=backend)
    assert loss.shape == ((0,) if reduction == "none" else ()) and torch.all(loss == 0)
    loss.sum().backward()
    assert pred.grad.shape == pred.shape


def test_empty_batch_still_checks_the_backend_name():
    q = torch.randn(0, 6, 7, 1, 8)
    with pytest.raises(ValueError, match="unknown backend='fastest'"):
        na2d(q, q, q, 3, backend="fastest")


# ---- float64 under automatic dispatch ------------------------------------------------------------


def test_float64_runs_with_the_default_backend():
    q, k, v = (torch.randn(1, 9, 8, 2, 8, dtype=torch.float64) for _ in range(3))
    out = na2d(q, k, v, 3)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, na2d(q, k, v, 3, backend="torch"), rtol=0, atol=0)
    qkv = torch.randn(1, 9, 8, 48, dtype=torch.float64)
    params = [torch.ones(8, dtype=torch.float64), torch.zeros(8, dtype=torch.float64)] * 2
    assert na2d_qknorm_rope(qkv, *params, heads=2, kernel_size=3).dtype == torch.float64


@needs_natten
def test_natten_declines_what_it_cannot_run():
    q = torch.randn(1, 9, 8, 2, 8, dtype=torch.float64)
    nb = neighborhood(3, 1, False, (9, 8))
    reasons = na2d_dispatcher.explain(q, q, q, nb, 0.3)
    assert "float32, bfloat16 and float16 only, got torch.float64" in reasons["natten"]
    with pytest.warns(RuntimeWarning, match="backend='natten' cannot run this call.*falling back to 'torch'"):
        out = na2d(q, q, q, 3, backend="natten")
    assert out.dtype == torch.float64


@needs_natten
def test_natten_is_not_picked_automatically_where_it_would_run_flex_attention():
    q = torch.randn(1, 9, 8, 2, 8)
    reasons = na2d_dispatcher.explain(q, q, q, neighborhood(3, 1, False, (9, 8)), 0.3)
    assert "flex attention" in reasons["natten"] and "backend='natten'" in reasons["natten"]
    assert na2d_dispatcher.select(None, q, q, q, neighborhood(3, 1, False, (9, 8)), 0.3).name == "torch"


# ---- LayerNorm parameters of another dtype than qkv -----------------------------------------------


MIXED = [(torch.bfloat16, torch.float32), (torch.float32, torch.bfloat16), (torch.float64, torch.float32),
         (torch.float16, torch.float32)]


TOLERANCE = {torch.float64: 1e-9, torch.float32: 1e-4, torch.bfloat16: 6e-2, torch.float16: 1e-2}
ROUNDING = {torch.float64: 1e-12, torch.float32: 1e-6, torch.bfloat16: 8e-3, torch.float16: 1e-3}


@pytest.mark.parametrize("backend", ["torch", pytest.param("triton", marks=[needs_triton, pytest.mark.slow])])
@pytest.mark.parametrize("qkv_dtype, param_dtype", MIXED, ids=lambda d: str(d).replace("torch.", ""))
def test_norm_parameters_of_another_dtype_are_used_as_they_are(backend, qkv_dtype, param_dtype):
    """LayerNorm in fp32 (at least) with the parameters as given, output in qkv's dtype; each
    gradient in its tensor's dtype. Compared with the float64 computation of the same numbers."""
    if backend == "triton" and qkv_dtype == torch.float64:
        pytest.skip("the triton backend runs fp32, bf16 and fp16")
    qkv = (torch.randn(1, 8, 9, 3 * 2 * 16) * 2).to(qkv_dtype)
    params = [(torch.randn(16) * 0.3 + (1.0 if i % 2 == 0 else 0.0)).to(param_dtype) for i in range(4)]
    mixed_qkv, mixed_params = qkv.clone().requires_grad_(), [p.clone().requires_grad_() for p in params]
    out = na2d_qknorm_rope(mixed_qkv, *mixed_params, heads=2, kernel_size=3, backend=backend)
    exact_qkv, exact_params = qkv.double().requires_grad_(), [p.double().requires_grad_() for p in params]
    exact = na2d_qknorm_rope(exact_qkv, *exact_params, heads=2, kernel_size=3, backend="torch")
    assert out.dtype == qkv_dtype
    tolerance = TOLERANCE[qkv_dtype]
    torch.testing.assert_close(out.double(), exact, rtol=tolerance, atol=tolerance)
    grad = torch.randn(out.shape, dtype=torch.float64)
    out.backward(grad.to(out.dtype))
    exact.backward(grad)
    assert mixed_qkv.grad.dtype == qkv_dtype and all(p.grad.dtype == param_dtype for p in mixed_params)
    for got, want in zip([mixed_qkv.grad, *(p.grad for p in mixed_params)], [exact_qkv.grad, *(p.grad for p in exact_params)]):
        # The computation's error (qkv's precision) plus the rounding of the result to its own dtype.
        torch.testing.assert_close(got.double(), want, rtol=ROUNDING[got.dtype], atol=8 * tolerance * want.abs().max().item())


@pytest.mark.parametrize("backend", [None, "torch", pytest.param("triton", marks=needs_triton)])
@pytest.mark.parametrize("qkv_dtype", [torch.float32, torch.bfloat16, torch.float16], ids=lambda d: str(d).replace("torch.", ""))
def test_float64_norm_parameters_beside_a_narrower_qkv_are_refused_by_name(backend, qkv_dtype):
    """The op computes in qkv's precision: float64 parameters beside a float32 qkv once gave a float32
    result without a word. Which of the four is float64 is drawn at random."""
    names = ["q_norm_weight", "q_norm_bias", "k_norm_weight", "k_norm_bias"]
    wide = names[int(torch.randint(0, 4, ()))]
    qkv = torch.randn(1, 8, 9, 3 * 2 * 16).to(qkv_dtype)
    params = {n: (torch.randn(16) * 0.3 + (1.0 if "weight" in n else 0.0)).to(torch.float64 if n == wide else torch.float32)
              for n in names}
    with pytest.raises(TypeError, match=rf"^{wide} must not be float64 beside qkv of dtype {qkv_dtype} .*got torch.float64$"):
        na2d_qknorm_rope(qkv, *params.values(), heads=2, kernel_size=3, backend=backend)
    # The same numbers with qkv in float64 run, in float64.
    out = na2d_qknorm_rope(qkv.double(), *params.values(), heads=2, kernel_size=3, backend="torch")
    assert out.dtype == torch.float64 and torch.isfinite(out).all()


# ---- non-finite inputs ---------------------------------------------------------------------------

SIDE, KERNEL, TILE = 12, 3, 8  # the interpreter's Triton tile is 8 x 8 queries (the CUDA kernels' too)


def queries_seeing(position: int) -> torch.Tensor:
    """Bool [SIDE]: the queries of one axis whose window holds key ``position`` (the oracle's window rule)."""
    return axis_mask(SIDE, KERNEL, 1, False)[:, position]


def queries_of_tiles_loading(position: int, tile: int = TILE) -> torch.Tensor:
    """Bool [SIDE]: the queries of every ``tile``-query block whose halo (the union of its windows) holds it."""
    mask = axis_mask(SIDE, KERNEL, 1, False)
    hit = torch.zeros(SIDE, dtype=torch.bool)
    for start in range(0, SIDE, tile):
        block = slice(start, min(start + tile, SIDE))
        halo = mask[block].any(0)
        hit[block] = bool(halo[position])
    return hit


def with_one(bad: float, which: str, x0: int, y0: int, head: int = 1, channel: int = 5):
    q, k, v = (torch.randn(2, SIDE, SIDE, 2, 16) for _ in range(3))
    tensors = {"query": q, "key": k, "value": v}
    tensors[which][1, x0, y0, head, channel] = bad
    return tensors


def non_finite_queries(out: torch.Tensor) -> torch.Tensor:
    """Bool [B, X, Y, heads]: outputs with any non-finite channel."""
    return ~torch.isfinite(out).all(-1)


def expected_set(rows: torch.Tensor, cols: torch.Tensor, head: int = 1) -> torch.Tensor:
    expected = torch.zeros(2, SIDE, SIDE, 2, dtype=torch.bool)
    expected[1, :, :, head] = rows[:, None] & cols[None, :]
    return expected


POSITIONS = [(5, 6), (0, 11), (7, 8)]  # inside a tile, at a corner, on a tile boundary


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("x0, y0", POSITIONS)
def test_reference_keeps_a_non_finite_value_in_the_windows_that_hold_it(bad, x0, y0):
    out = na2d(**with_one(bad, "value", x0, y0), kernel_size=KERNEL, backend="torch")
    assert torch.equal(non_finite_queries(out), expected_set(queries_seeing(x0), queries_seeing(y0)))
    assert torch.isfinite(out[..., [c for c in range(16) if c != 5]]).all()  # and in its channel


def test_automatic_cpu_dispatch_is_the_reference_for_non_finite_values():
    tensors = with_one(float("nan"), "value", 5, 6)
    torch.testing.assert_close(na2d(**tensors, kernel_size=KERNEL), na2d(**tensors, kernel_size=KERNEL, backend="torch"),
                               rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("which", ["query", "key"])
@pytest.mark.parametrize("backend", ["torch", pytest.param("triton", marks=needs_triton),
                                     pytest.param("natten", marks=needs_natten)])
def test_non_finite_query_or_key_stays_where_it_belongs_in_every_backend(backend, which):
    """A NaN query spoils its own output; a NaN key the outputs of the queries whose window holds it."""
    x0, y0 = 5, 6
    out = quiet(na2d, **with_one(float("nan"), which, x0, y0), kernel_size=KERNEL, backend=backend)
    if which == "query":
        rows, cols = torch.arange(SIDE) == x0, torch.arange(SIDE) == y0
    else:
        rows, cols = queries_seeing(x0), queries_seeing(y0)
    assert torch.equal(non_finite_queries(out), expected_set(rows, cols))


@needs_triton
@pytest.mark.parametrize("x0, y0", POSITIONS)
def test_triton_spreads_a_non_finite_value_to_the_query_tiles_that_load_it(x0, y0):
    """The documented difference: masked keys get probability 0, and 0 * NaN is NaN in the P @ V
    product, so every query of a tile whose halo holds the value sees it (in that channel only)."""
    out = na2d(**with_one(float("nan"), "value", x0, y0), kernel_size=KERNEL, backend="triton")
    expected = expected_set(queries_of_tiles_loading(x0), queries_of_tiles_loading(y0))
    assert torch.equal(non_finite_queries(out), expected)
    assert expected.sum() > expected_set(queries_seeing(x0), queries_seeing(y0)).sum()
    assert torch.isfinite(out[..., [c for c in range(16) if c != 5]]).all()


@needs_natten
def test_natten_on_the_cpu_spreads_a_non_finite_value_over_its_whole_head():
    """natten's CPU path (torch's flex attention) multiplies every masked key's probability 0 by its
    value: the whole (batch, head) plane of that channel turns NaN. Why auto-selection skips it there."""
    out = quiet(na2d, **with_one(float("nan"), "value", 5, 6), kernel_size=KERNEL, backend="natten")
    assert torch.equal(non_finite_queries(out), expected_set(torch.ones(SIDE, dtype=torch.bool), torch.ones(SIDE, dtype=torch.bool)))


@pytest.mark.cuda
@pytest.mark.parametrize("x0, y0", POSITIONS)
def test_cuda_keeps_a_non_finite_value_within_the_tiles_that_load_it(x0, y0):
    """The CUDA kernels stage 8 x 8 query tiles: a non-finite value reaches at least the queries whose
    window holds it and at most those of the tiles whose halo holds it, in its (batch, head, channel)."""
    tensors = {n: t.cuda() for n, t in with_one(float("nan"), "value", x0, y0).items()}
    out = na2d(**tensors, kernel_size=KERNEL, backend="cuda").cpu()
    spread = non_finite_queries(out)
    assert torch.equal(spread & expected_set(queries_seeing(x0), queries_seeing(y0)),
                       expected_set(queries_seeing(x0), queries_seeing(y0)))
    assert not (spread & ~expected_set(queries_of_tiles_loading(x0), queries_of_tiles_loading(y0))).any()
    assert torch.isfinite(out[..., [c for c in range(16) if c != 5]]).all()
