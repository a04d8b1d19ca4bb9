"""Autocast and the ops (``surge_ops._autocast``): an op reads autocast once, at its call, and its
backend runs outside it, so a plain eager call, a compiled one and one without autocast compute the
same; autocast's dtype still reaches the Linear-fusing ops as their compute dtype."""

from __future__ import annotations

import pytest
import torch

import surge_ops
from surge_ops._autocast import compute_dtype_of


def ops():
    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 9, 10, 2, 16) for _ in range(3))
    qkv = torch.randn(2, 9, 10, 3 * 2 * 16)
    norm = [torch.rand(16) + 0.5, torch.randn(16) * 0.1, torch.rand(16) + 0.5, torch.randn(16) * 0.1]
    return {
        "na1d": ((q[:, 0], k[:, 0], v[:, 0]), lambda q, k, v: surge_ops.na1d(q, k, v, kernel_size=5, backend="torch")),
        "na2d": ((q, k, v), lambda q, k, v: surge_ops.na2d(q, k, v, kernel_size=5, backend="torch")),
        "na3d": ((q[:, :4, :5].unsqueeze(1).expand(-1, 4, -1, -1, -1, -1).contiguous(),) * 3,
                 lambda q, k, v: surge_ops.na3d(q, k, v, kernel_size=3, backend="torch")),
        "na2d_qknorm_rope": ((qkv, *norm), lambda qkv, *p: surge_ops.na2d_qknorm_rope(
            qkv, *p, heads=2, kernel_size=5, backend="torch")),
    }


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("name", list(ops()))
def test_an_eager_call_computes_the_same_under_autocast(name, dtype):
    """Forward and gradients, bf16 CPU autocast around the call and its backward, against the call
    without it (they differed by up to 0.025 in fp32 when the reference's matmuls took autocast's bf16)."""
    inputs, op = ops()[name]
    inputs = [t.to(dtype) if i == 0 or name != "na2d_qknorm_rope" else t for i, t in enumerate(inputs)]

    def run(autocast: bool):
        leaves = [t.detach().clone().requires_grad_() for t in inputs]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            out = op(*leaves)
            out = out[0] if isinstance(out, tuple) else out
            grads = torch.autograd.grad(out, leaves, torch.ones_like(out))
        return out, grads

    (want, want_grads), (got, got_grads) = run(False), run(True)
    assert got.dtype == want.dtype and torch.equal(got, want)
    for g, w in zip(got_grads, want_grads):
        assert torch.equal(g, w)


def test_the_linear_fusing_ops_still_read_autocast_at_the_call():
    x = torch.randn(2, 3)
    assert compute_dtype_of(x) == torch.float32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert compute_dtype_of(x) == torch.bfloat16
