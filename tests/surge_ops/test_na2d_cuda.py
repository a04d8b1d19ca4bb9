"""The CUDA na2d kernels (csrc/na2d) against the torch reference run in float64 on the GPU; their
stride form (NATTEN's query stride, ``TestStride``) against the float64 dense-mask oracle of the na tests.

Every buffer the extension allocates is NaN-filled first (kernel_checks.poisoned_allocations), so an
element the kernels fail to write shows up as NaN. fp32 runs with TF32 off (exact FMA kernels) except
in the TF32 tests, which allow it and so run the tensor-core kernels on fp32 inputs.
"""

from __future__ import annotations

import pytest
import torch

import surge_ops
from surge_ops._checks import Window, neighborhood
from surge_ops.na import op as na_op
from surge_ops.na.reference import na_reference, na_reference_backward
from surge_ops.na2d import cuda as na2d_cuda
from surge_ops.na2d.reference import na2d_reference, na2d_reference_backward
from .kernel_checks import (  # noqa: F401
    NAD_STAGES, TF32_EXACT_BELOW, TF32_TOLERANCE, TOLERANCE, matmul_tf32, poisoned_and_strict, rel_err,
)
from .na_oracle import dense_na

REASON = na2d_cuda.BACKEND.unavailable()
pytestmark = [pytest.mark.cuda, pytest.mark.skipif(REASON is not None, reason=str(REASON))]



def make_inputs(B, X, Y, H, D, dtype, kv_heads=None):
    q = torch.randn(B, X, Y, H, D, device="cuda", dtype=dtype)
    kv_shape = (B, X, Y, kv_heads or H, D)
    return q, torch.randn(kv_shape, device="cuda", dtype=dtype), torch.randn(kv_shape, device="cuda", dtype=dtype)


def run_backend(q, k, v, nb, scale, grad_out):
    out, lse = na2d_cuda.BACKEND.forward(q, k, v, nb, scale)
    grads = na2d_cuda.BACKEND.backward(grad_out, q, k, v, out, lse, nb, scale)
    return out, lse, grads


def assert_close_to(q, k, v, result, expected, tolerance=None) -> dict:
    """rel_err of out, lse, dq, dk, dv (``result``) against the float64 ``expected``, each under the
    dtype's tolerance; outputs of the inputs' shapes and dtypes (lse fp32)."""
    (out, lse, grads), (ref_out, ref_lse, ref_grads) = result, expected
    errors = {"out": rel_err(out, ref_out), "lse": rel_err(lse, ref_lse)}
    errors.update({name: rel_err(g, r) for name, g, r in zip(("dq", "dk", "dv"), grads, ref_grads)})
    assert out.dtype == q.dtype and out.shape == q.shape and lse.dtype == torch.float32
    assert all(g.shape == t.shape and g.dtype == t.dtype for g, t in zip(grads, (q, k, v)))
    assert max(errors.values()) < (tolerance or TOLERANCE[q.dtype]), errors
    return errors


def check_against_reference(q, k, v, kernel_size, dilation=1, tolerance=None):
    nb = neighborhood(kernel_size, dilation, False, q.shape[1:3])
    scale = q.shape[-1] ** -0.5
    grad_out = torch.randn_like(q)
    result = run_backend(q, k, v, nb, scale, grad_out)
    q64, k64, v64 = (t.double() for t in (q, k, v))
    expected = (*na2d_reference(q64, k64, v64, nb, scale),
                na2d_reference_backward(grad_out.double(), q64, k64, v64, nb, scale))
    errors = assert_close_to(q, k, v, result, expected, tolerance)
    return nb, scale, grad_out, result, errors


# The NAD decoder's stages for a 512 x 512 image: (side, heads), D = 64, k = 9.


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
@pytest.mark.parametrize("side,heads", NAD_STAGES, ids=[f"{s}x{s}h{h}" for s, h in NAD_STAGES])
def test_nad_stage_shapes(side, heads, dtype):
    check_against_reference(*make_inputs(1, side, side, heads, 64, dtype), 9)


ODD_CASES = {
    # name: (B, X, Y, H, kv_heads, D, kernel_size, dilation)
    "borders-nonsquare-batch": (2, 11, 13, 2, 2, 32, 5, 1),
    "not-tile-divisible-k9": (1, 19, 23, 3, 3, 64, 9, 1),
    "dilation2": (1, 30, 27, 2, 2, 64, 5, 2),
    "per-axis-kernel-dilation": (1, 25, 34, 2, 2, 32, (3, 7), (3, 2)),
    "even-kernel": (2, 20, 17, 1, 1, 64, 8, 1),
    "even-kernel-dilation": (1, 26, 21, 2, 2, 32, (6, 4), (2, 3)),
    "kernel13-bigger-than-tile": (1, 14, 31, 1, 1, 64, 13, 1),
    "kernel11-dilation2": (1, 40, 24, 1, 1, 32, 11, (3, 2)),
    "gqa": (2, 17, 18, 4, 2, 64, 9, 1),
    "head-dim-128": (1, 21, 19, 2, 2, 128, 9, 1),
    "head-dim-16": (1, 15, 12, 3, 3, 16, 7, 1),
    "kernel-equals-map": (1, 9, 10, 1, 1, 64, 9, 1),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("case", list(ODD_CASES), ids=list(ODD_CASES))
def test_odd_shapes(case, dtype):
    B, X, Y, H, kv_heads, D, kernel_size, dilation = ODD_CASES[case]
    check_against_reference(*make_inputs(B, X, Y, H, D, dtype, kv_heads), kernel_size, dilation)


TF32_CASES = ["borders-nonsquare-batch", "not-tile-divisible-k9", "dilation2", "even-kernel-dilation",
              "kernel13-bigger-than-tile", "gqa", "head-dim-128", "head-dim-16"]


@pytest.mark.parametrize("case", ["nad-512x512h1", "nad-64x64h8", *TF32_CASES])
def test_tf32_tensor_cores(case):
    """allow_tf32 puts fp32 on the tensor cores: TF32 accuracy, and measurably not the exact kernels."""
    if case.startswith("nad-"):
        side, heads = {"nad-512x512h1": (512, 1), "nad-64x64h8": (64, 8)}[case]
        shape, kernel_size, dilation = (1, side, side, heads, heads, 64), 9, 1
    else:
        B, X, Y, H, kv_heads, D, kernel_size, dilation = ODD_CASES[case]
        shape = (B, X, Y, H, kv_heads, D)
    B, X, Y, H, kv_heads, D = shape
    q, k, v = make_inputs(B, X, Y, H, D, torch.float32, kv_heads)
    with matmul_tf32(True):
        *_, errors = check_against_reference(q, k, v, kernel_size, dilation, tolerance=TF32_TOLERANCE)
    assert errors["out"] > TF32_EXACT_BELOW, f"exact-fp32 accuracy with TF32 allowed: {errors}"


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_strided_views_of_packed_qkv(dtype):
    """q, k, v as strided slices of one packed tensor (the fused op's layout) give the same result."""
    B, X, Y, H, D = 2, 13, 20, 2, 64
    packed = torch.randn(B, X, Y, 3, H, D, device="cuda", dtype=dtype)
    q, k, v = packed.unbind(3)
    assert not q.is_contiguous()
    check_against_reference(q, k, v, 7, (1, 2))


@pytest.mark.parametrize("precision", ["fp32", "tf32", "bf16"])
def test_deterministic(precision):
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    q, k, v = make_inputs(2, 37, 29, 2, 64, dtype)
    nb = neighborhood(9, 1, False, q.shape[1:3])
    grad_out = torch.randn_like(q)
    with matmul_tf32(precision == "tf32"):
        first = run_backend(q, k, v, nb, 0.125, grad_out)
        second = run_backend(q, k, v, nb, 0.125, grad_out)
    for a, b in zip([first[0], first[1], *first[2]], [second[0], second[1], *second[2]]):
        assert torch.equal(a, b)


def test_public_op_autograd_matches_reference():
    q, k, v = (t.requires_grad_() for t in make_inputs(1, 24, 20, 2, 32, torch.float32))
    out = surge_ops.na2d(q, k, v, 5, dilation=(1, 2), backend="cuda")
    grad_out = torch.randn_like(out)
    out.backward(grad_out)
    nb = neighborhood(5, (1, 2), False, q.shape[1:3])
    q64, k64, v64 = (t.detach().double() for t in (q, k, v))
    ref_out, _ = na2d_reference(q64, k64, v64, nb, 32**-0.5)
    ref_grads = na2d_reference_backward(grad_out.double(), q64, k64, v64, nb, 32**-0.5)
    assert rel_err(out.detach(), ref_out) < 1e-5
    for t, ref in zip((q, k, v), ref_grads):
        assert rel_err(t.grad, ref) < 1e-5


def test_unsupported_calls_fall_back_with_reason():
    q, k, v = make_inputs(1, 12, 12, 1, 64, torch.float32)
    nb = neighborhood(3, 1, True, q.shape[1:3])
    assert "causal" in na2d_cuda.BACKEND.unsupported(q, k, v, nb, 1.0)
    assert "head_dim" in na2d_cuda.BACKEND.unsupported(*make_inputs(1, 12, 12, 1, 48, torch.float32), nb, 1.0)
    assert "cpu" in na2d_cuda.BACKEND.unsupported(q.cpu(), k.cpu(), v.cpu(), nb, 1.0)
    with pytest.warns(RuntimeWarning, match="causal"):
        surge_ops.na2d(q, k, v, 3, is_causal=True, backend="cuda")


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_opcheck(dtype):
    from surge_ops.na2d.op import na2d_backward, na2d_forward

    q, k, v = (t.requires_grad_() for t in make_inputs(1, 12, 11, 2, 32, dtype))
    args = (q, k, v, [5, 3], [1, 2], [False, False], 32**-0.5, "cuda")
    torch.library.opcheck(na2d_forward, args)
    out, lse = na2d_forward(*args)
    grad_args = (torch.randn_like(out), q.detach(), k.detach(), v.detach(), out.detach(), lse.detach(), *args[3:])
    torch.library.opcheck(na2d_backward, grad_args)


# ---- NATTEN's query stride (na2d_cuda.GENERAL: non-causal, no additional keys/values) ----------------


def stride_window(kernel_size, stride, dilation) -> Window:
    pair = lambda value: value if isinstance(value, tuple) else (value, value)  # noqa: E731
    return Window(pair(kernel_size), pair(stride), pair(dilation), (False, False))


def run_stride_form(q, k, v, window, scale, grad_out):
    out, lse = na2d_cuda.GENERAL.forward(q, k, v, window, scale)
    grads = na2d_cuda.GENERAL.backward(grad_out, q, k, v, out, lse, window, scale)
    return out, lse, grads


def dense_oracle(q, k, v, window, scale, grad_out):
    """(out, lse, (dq, dk, dv)) in float64 from tests/surge_ops/na_oracle.py (its N x N mask: small maps
    only), the gradients by autograd through it."""
    q64, k64, v64 = (t.detach().double().requires_grad_() for t in (q, k, v))
    out, lse = dense_na(q64, k64, v64, *window, scale)
    grads = torch.autograd.grad(out, (q64, k64, v64), grad_out.double())
    return out.detach(), lse.detach(), grads


def check_stride(q, k, v, window, tolerance=None, oracle=dense_oracle) -> dict:
    scale = q.shape[-1] ** -0.5
    grad_out = torch.randn_like(q)
    result = run_stride_form(q, k, v, window, scale, grad_out)
    return assert_close_to(q, k, v, result, oracle(q, k, v, window, scale, grad_out), tolerance)


def reference_oracle(q, k, v, window, scale, grad_out):
    """The same from the torch reference in float64 (windows gathered chunk by chunk: any map size;
    test_na.py ties it to the dense oracle)."""
    q64, k64, v64 = (t.double() for t in (q, k, v))
    return (*na_reference(q64, k64, v64, window, scale),
            na_reference_backward(grad_out.double(), q64, k64, v64, window, scale)[:3])


STRIDE_CASES = {
    # name: (B, X, Y, H, kv_heads, D, kernel_size, stride, dilation)
    "stride-2-not-tile-divisible": (1, 19, 23, 2, 2, 32, 5, 2, 1),
    "per-axis-stride-batch": (2, 21, 17, 2, 2, 64, (5, 7), (2, 3), 1),
    "stride-equals-kernel-blocked": (1, 20, 18, 1, 1, 64, (5, 3), (5, 3), 1),
    "stride-equals-kernel-ragged": (1, 23, 19, 2, 2, 32, 4, 4, 1),
    "even-kernel": (1, 22, 25, 2, 2, 64, (6, 8), (3, 5), 1),
    "dilation2": (1, 30, 27, 2, 2, 64, 5, (2, 3), 2),
    "per-axis-dilation": (1, 25, 34, 2, 2, 32, (3, 7), (3, 4), (3, 2)),
    "gqa": (2, 17, 18, 4, 2, 64, 9, 2, 1),
    "mqa-3-heads": (1, 14, 13, 3, 1, 16, 7, 6, 1),
    "kernel13-stride-bigger-than-tile": (1, 14, 31, 1, 1, 64, 13, (7, 13), 1),
    "head-dim-128": (1, 21, 19, 2, 2, 128, 9, 3, 1),
    "under-two-tiles": (1, 9, 15, 2, 2, 64, 9, (4, 9), 1),
    "one-tile": (2, 5, 6, 2, 1, 32, (3, 2), (2, 2), 1),
}
STRIDE_TF32_CASES = ["stride-2-not-tile-divisible", "per-axis-stride-batch", "dilation2", "gqa", "head-dim-128",
                     "under-two-tiles"]
# every stride pair of one kernel, on a map no tile divides (dilation 1, then 2 and 3)
EVERY_STRIDE = {"k5x4": ((19, 13), (5, 4), (1, 1)), "k3x6-dilated": ((26, 21), (3, 6), (2, 3))}
# The NAD stages with stride 2 (the general Triton tests' realistic shapes): (side, heads), D = 64, k = 9.
STRIDE_NAD_STAGES = [(128, 4), (512, 1)]


class TestStride:
    """na2d_cuda.GENERAL, the kernels with a stride, against the float64 oracle: forward and every
    gradient, in bf16, fp16, fp32 (exact) and fp32 on TF32."""

    @pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
    @pytest.mark.parametrize("case", list(STRIDE_CASES), ids=list(STRIDE_CASES))
    def test_cases(self, case, dtype):
        B, X, Y, H, kv_heads, D, kernel_size, stride, dilation = STRIDE_CASES[case]
        check_stride(*make_inputs(B, X, Y, H, D, dtype, kv_heads), stride_window(kernel_size, stride, dilation))

    @pytest.mark.parametrize("case", STRIDE_TF32_CASES)
    def test_tf32_tensor_cores(self, case):
        B, X, Y, H, kv_heads, D, kernel_size, stride, dilation = STRIDE_CASES[case]
        q, k, v = make_inputs(B, X, Y, H, D, torch.float32, kv_heads)
        with matmul_tf32(True):
            errors = check_stride(q, k, v, stride_window(kernel_size, stride, dilation), tolerance=TF32_TOLERANCE)
        assert errors["out"] > TF32_EXACT_BELOW, f"exact-fp32 accuracy with TF32 allowed: {errors}"

    @pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
    @pytest.mark.parametrize("config", list(EVERY_STRIDE), ids=list(EVERY_STRIDE))
    def test_every_stride_of_the_kernel(self, config, dtype):
        (X, Y), kernel_size, dilation = EVERY_STRIDE[config]
        q, k, v = make_inputs(1, X, Y, 2, 32, dtype, 1)
        for sx in range(1, kernel_size[0] + 1):
            for sy in range(1, kernel_size[1] + 1):
                check_stride(q, k, v, Window(kernel_size, (sx, sy), dilation, (False, False)))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
    @pytest.mark.parametrize("side,heads", STRIDE_NAD_STAGES, ids=[f"{s}x{s}h{h}" for s, h in STRIDE_NAD_STAGES])
    def test_nad_stages(self, side, heads, dtype):
        """The issue's "NAD stages for na2d with stride 2": too big for the dense oracle's N x N mask, so
        against the float64 reference."""
        check_stride(*make_inputs(1, side, side, heads, 64, dtype), stride_window(9, 2, 1), oracle=reference_oracle)

    def test_nad_stage_tf32(self):
        q, k, v = make_inputs(1, 128, 128, 4, 64, torch.float32)
        with matmul_tf32(True):
            errors = check_stride(q, k, v, stride_window(9, 2, 1), tolerance=TF32_TOLERANCE, oracle=reference_oracle)
        assert errors["out"] > TF32_EXACT_BELOW, errors

    @pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
    def test_strided_views_of_packed_qkv(self, dtype):
        packed = torch.randn(2, 13, 20, 3, 2, 64, device="cuda", dtype=dtype)
        q, k, v = packed.unbind(3)
        check_stride(q, k, v, stride_window(7, (3, 2), (1, 2)))

    def test_public_op_by_name_with_autograd(self):
        """surge_ops.na2d(..., stride=..., backend="cuda") runs it (no fallback), through autograd."""
        import warnings

        q, k, v = (t.requires_grad_() for t in make_inputs(2, 24, 20, 2, 32, torch.float32, 1))
        window = stride_window(5, (2, 3), (1, 2))
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            out = surge_ops.na2d(q, k, v, 5, stride=(2, 3), dilation=(1, 2), backend="cuda")
        grad_out = torch.randn_like(out)
        out.backward(grad_out)
        ref_out, _, ref_grads = dense_oracle(q, k, v, window, 32**-0.5, grad_out)
        assert rel_err(out.detach(), ref_out) < TOLERANCE[torch.float32]
        for t, ref in zip((q, k, v), ref_grads):
            assert rel_err(t.grad, ref) < TOLERANCE[torch.float32]

    def test_automatic_selection_takes_it(self):
        from surge_ops.na2d.op import dispatcher

        q, k, v = make_inputs(1, 16, 16, 2, 32, torch.bfloat16)
        extra = q.new_zeros(1, 0, 2, 32)
        args = (q, k, v, stride_window(5, 2, 1), 0.3, extra, extra.clone())
        assert dispatcher.explain(*args)["cuda"] is None
        assert dispatcher.select(None, *args).name == "cuda"

    def test_refusals(self):
        q, k, v = make_inputs(1, 12, 12, 1, 64, torch.float32)
        extra = q.new_zeros(1, 3, 1, 64)
        causal = Window((3, 3), (2, 2), (1, 1), (True, False))
        assert "causal" in na2d_cuda.GENERAL.unsupported(q, k, v, causal, 1.0)
        assert "additional keys" in na2d_cuda.GENERAL.unsupported(q, k, v, stride_window(3, 2, 1), 1.0, extra, extra)
        assert "head_dim" in na2d_cuda.GENERAL.unsupported(*make_inputs(1, 12, 12, 1, 48, torch.float32),
                                                           stride_window(3, 2, 1), 1.0)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
    def test_opcheck_general_custom_op(self, dtype):
        q, k, v = (t.requires_grad_() for t in make_inputs(1, 12, 11, 2, 32, dtype))
        extra = [q.new_zeros(1, 0, 2, 32) for _ in range(2)]
        args = (q, k, v, *extra, [5, 3], [2, 3], [1, 2], [False, False], 32**-0.5, "cuda")
        torch.library.opcheck(na_op.na_forward, args)
        out, lse = na_op.na_forward(*args)
        grad_args = (torch.randn_like(out), q.detach(), k.detach(), v.detach(), *extra, out.detach(), lse.detach(),
                     *args[5:])
        torch.library.opcheck(na_op.na_backward, grad_args)
