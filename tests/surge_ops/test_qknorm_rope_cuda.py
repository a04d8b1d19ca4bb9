"""The CUDA na2d_qknorm_rope (LayerNorm + RoPE passes + the csrc/na2d kernels) against the torch
reference run in float64 on the GPU; opcheck and torch.compile of a small NAD-like block."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import surge_ops
from surge_ops._checks import neighborhood
from surge_ops.qknorm_rope import cuda as fused_cuda
from surge_ops.qknorm_rope.reference import na2d_qknorm_rope_reference, na2d_qknorm_rope_reference_backward
from .kernel_checks import (  # noqa: F401
    NAD_STAGES, TF32_EXACT_BELOW, TOLERANCE, assert_fused_within, fused_grad_errors, matmul_tf32, poisoned_and_strict,
    rel_err,
)

REASON = fused_cuda.BACKEND.unavailable()
pytestmark = [pytest.mark.cuda, pytest.mark.skipif(REASON is not None, reason=str(REASON))]

EPS = 1e-6


def make_inputs(B, X, Y, H, D, dtype):
    qkv = torch.randn(B, X, Y, 3 * H * D, device="cuda", dtype=dtype) * 2 + 0.5
    params = [torch.randn(D, device="cuda", dtype=dtype) * s + o for s, o in ((0.5, 1.0), (0.3, 0.0), (0.5, 1.0), (0.3, 0.0))]
    return qkv, params


def check_against_reference(qkv, params, heads, kernel_size, dilation=1, rope=True, tf32=False, grad_out=None,
                            backend=fused_cuda.BACKEND):
    D = qkv.shape[-1] // (3 * heads)
    nb = neighborhood(kernel_size, dilation, False, qkv.shape[1:3])
    scale = D**-0.5
    with matmul_tf32(tf32):
        out, lse = backend.forward(qkv, params, heads, nb, EPS, rope, scale)
        grad_out = torch.randn_like(out) if grad_out is None else grad_out
        grads = backend.backward(grad_out, qkv, params, out, lse, heads, nb, EPS, rope, scale)
    # fp32 against float64; bf16/fp16 against the reference in their own dtype, which rounds the
    # normalised and rotated q/k to it exactly where the kernels do (attention itself runs in fp32).
    ref_dtype = torch.float64 if qkv.dtype == torch.float32 else qkv.dtype
    qkv_ref, params_ref = qkv.to(ref_dtype), [p.to(ref_dtype) for p in params]
    ref_out, ref_lse = na2d_qknorm_rope_reference(qkv_ref, params_ref, heads, nb, EPS, rope, scale)
    ref_grads = na2d_qknorm_rope_reference_backward(grad_out.to(ref_dtype), qkv_ref, params_ref, heads, nb, EPS, rope, scale)
    errors = {"out": rel_err(out, ref_out), "lse": rel_err(lse, ref_lse), **fused_grad_errors(grads, ref_grads, rope, tf32)}
    assert out.shape == (*qkv.shape[:-1], heads * D) and out.dtype == qkv.dtype
    assert all(g.shape == t.shape and g.dtype == t.dtype for g, t in zip(grads, (qkv, *params)))
    assert_fused_within(errors, qkv.dtype, parameter_tolerance=TOLERANCE, tf32=tf32)
    if tf32:
        assert errors["out"] > TF32_EXACT_BELOW, f"exact-fp32 accuracy with TF32 allowed: {errors}"
    return grads




@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
@pytest.mark.parametrize("side,heads", NAD_STAGES, ids=[f"{s}x{s}h{h}" for s, h in NAD_STAGES])
def test_nad_stage_shapes(side, heads, dtype):
    check_against_reference(*make_inputs(1, side, side, heads, 64, dtype), heads, 9)


ODD_CASES = {
    # name: (B, X, Y, H, D, kernel_size, dilation, rope)
    "borders-nonsquare-batch": (2, 11, 13, 2, 32, 5, 1, True),
    "not-tile-divisible": (1, 19, 23, 3, 64, 9, 1, True),
    "dilation2": (1, 30, 27, 2, 64, 5, 2, True),
    "even-kernel-per-axis-dilation": (1, 26, 21, 2, 32, (6, 4), (2, 3), True),
    "head-dim-128": (1, 21, 19, 2, 128, 9, 1, True),
    "no-rope": (2, 13, 17, 2, 64, 7, 1, False),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("case", list(ODD_CASES), ids=list(ODD_CASES))
def test_odd_shapes(case, dtype):
    B, X, Y, H, D, kernel_size, dilation, rope = ODD_CASES[case]
    check_against_reference(*make_inputs(B, X, Y, H, D, dtype), H, kernel_size, dilation, rope)


@pytest.mark.parametrize("case", ["nad-128x128h4", "borders-nonsquare-batch", "dilation2", "head-dim-128", "no-rope"])
def test_tf32_tensor_cores(case):
    """allow_tf32: fp32 attention on TF32 tensor cores (the LayerNorm/RoPE passes stay fp32)."""
    nad_stage = (1, 128, 128, 4, 64, 9, 1, True)
    B, X, Y, H, D, kernel_size, dilation, rope = nad_stage if case.startswith("nad") else ODD_CASES[case]
    check_against_reference(*make_inputs(B, X, Y, H, D, torch.float32), H, kernel_size, dilation, rope, tf32=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_deterministic(dtype):
    qkv, params = make_inputs(2, 33, 30, 2, 64, dtype)
    grad_out = torch.randn(*qkv.shape[:-1], qkv.shape[-1] // 3, device="cuda", dtype=dtype)
    first = check_against_reference(qkv, params, 2, 9, grad_out=grad_out)
    second = check_against_reference(qkv, params, 2, 9, grad_out=grad_out)
    for a, b in zip(first, second):
        assert torch.equal(a, b)


GRADIENT_PASS_CASES = {
    "nad-512x512h1": (1, 512, 512, 1, 64, 9, 1, True),
    "nad-32x32h16": (1, 32, 32, 16, 64, 9, 1, True),
    **ODD_CASES,
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("case", list(GRADIENT_PASS_CASES), ids=list(GRADIENT_PASS_CASES))
def test_gradient_pass_matches_the_reference_and_is_deterministic(case, dtype):
    """The LayerNorm/RoPE gradient pass (D/8 threads a row, parameter sums over blocks in a fixed order)
    against the reference, twice on the same inputs: the same bits."""
    B, X, Y, H, D, kernel_size, dilation, rope = GRADIENT_PASS_CASES[case]
    qkv, params = make_inputs(B, X, Y, H, D, dtype)
    grad_out = torch.randn(B, X, Y, H * D, device="cuda", dtype=dtype)
    first = check_against_reference(qkv, params, H, kernel_size, dilation, rope, grad_out=grad_out)
    again = check_against_reference(qkv, params, H, kernel_size, dilation, rope, grad_out=grad_out)
    assert all(torch.equal(a, b) for a, b in zip(first, again))


def test_opcheck():
    from surge_ops.qknorm_rope.op import na2d_qknorm_rope_backward, na2d_qknorm_rope_forward

    qkv, params = make_inputs(1, 12, 11, 2, 32, torch.float32)
    qkv.requires_grad_()
    for p in params:
        p.requires_grad_()
    args = (qkv, *params, 2, [5, 5], [1, 2], EPS, True, 32**-0.5, "cuda")
    torch.library.opcheck(na2d_qknorm_rope_forward, args)
    out, lse = na2d_qknorm_rope_forward(*args)
    grad_args = (torch.randn_like(out), qkv.detach(), *(p.detach() for p in params), out.detach(), lse.detach(),
                 *args[5:])
    torch.library.opcheck(na2d_qknorm_rope_backward, grad_args)


class TinyNadAttention(nn.Module):
    """qkv Linear -> fused QK-norm + RoPE + neighbourhood attention -> proj Linear, as the NAD block."""

    def __init__(self, dim: int, heads: int, kernel_size: int):
        super().__init__()
        head_dim = dim // heads
        self.heads, self.kernel_size = heads, kernel_size
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm, self.k_norm = nn.LayerNorm(head_dim, eps=EPS), nn.LayerNorm(head_dim, eps=EPS)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, backend: str) -> torch.Tensor:
        attended = surge_ops.na2d_qknorm_rope(
            self.qkv(x), self.q_norm.weight, self.q_norm.bias, self.k_norm.weight, self.k_norm.bias,
            heads=self.heads, kernel_size=self.kernel_size, backend=backend,
        )
        return x + self.proj(attended)


def test_torch_compile_fullgraph_block():
    block = TinyNadAttention(128, 2, 7).cuda()
    x = torch.randn(2, 20, 18, 128, device="cuda", requires_grad=True)
    eager = block(x, "cuda")  # also settles the backends' cached availability checks before tracing
    compiled = torch.compile(lambda t: block(t, "cuda"), fullgraph=True)
    out = compiled(x)
    out.square().mean().backward()
    compiled_grads = [x.grad.clone(), block.qkv.weight.grad.clone(), block.q_norm.weight.grad.clone()]
    x.grad = None
    block.zero_grad()
    ref = block(x, "torch")
    ref.square().mean().backward()
    assert rel_err(out.detach(), ref.detach()) < 1e-5
    assert rel_err(out.detach(), eager.detach()) < 1e-5
    for got, want in zip(compiled_grads, [x.grad, block.qkv.weight.grad, block.q_norm.weight.grad]):
        assert rel_err(got, want) < 1e-4
