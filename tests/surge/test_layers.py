"""The decoders' shared layers (``surge.models.layers``): the one-op Linear + ReLU against the two
calls it replaces, and when it steps aside (autograd, torch.compile, hooks, no bias)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from surge.models import weight_casts
from surge.models.layers import hooked, linear_relu
from tests.seeding import fresh_seed


def random_linear(generator, n_in: int, n_out: int) -> weight_casts.Linear:
    layer = weight_casts.Linear(n_in, n_out)
    with torch.no_grad():
        for p in layer.parameters():
            p.copy_(torch.randn(p.shape, generator=generator))
    return layer


@pytest.mark.parametrize("shape", [(7, 13), (2, 5, 3, 13), (1, 1, 13)], ids=["2d", "4d-channels-last", "one-row"])
@pytest.mark.parametrize("autocast", [None, torch.bfloat16, torch.float16])
def test_linear_relu_equals_relu_of_the_linear(shape, autocast, monkeypatch):
    generator = torch.Generator().manual_seed(fresh_seed())
    layer = random_linear(generator, 13, 11)
    x = torch.randn(shape, generator=generator)
    fused_ops = []
    real = torch._addmm_activation
    monkeypatch.setattr(torch, "_addmm_activation", lambda *a, **k: fused_ops.append(a[1].dtype) or real(*a, **k))
    with torch.no_grad(), torch.autocast("cpu", dtype=autocast or torch.bfloat16, enabled=autocast is not None):
        if autocast is not None:
            x = x.to(autocast)  # an activation under autocast: already in its dtype
        fused = linear_relu(layer, x)
        assert fused_ops == [x.dtype]  # one op, on operands in the compute dtype
        with weight_casts.enabled(False):
            # fp32 weights under autocast: autocast's Linear does the casts (CUDA autocast does not
            # cast the fused op's operands), so the two calls run
            fused_recast = linear_relu(layer, x)
            assert len(fused_ops) == (1 if autocast is not None else 2)
            if autocast is not None:  # an fp32 input under autocast: the two calls, never an fp32 GEMM
                assert linear_relu(layer, x.float()).dtype == autocast and len(fused_ops) == 1
        expected = F.relu(F.linear(x, layer.weight, layer.bias))
    assert fused.shape == (*shape[:-1], 11) and fused.dtype == expected.dtype
    torch.testing.assert_close(fused, expected, rtol=0, atol=0)
    torch.testing.assert_close(fused_recast, expected, rtol=0, atol=0)
    assert (expected == 0).any() and (expected > 0).any()  # the ReLU had work on both sides


def test_linear_relu_with_autograd_is_the_two_calls():
    generator = torch.Generator().manual_seed(fresh_seed())
    layer = random_linear(generator, 9, 6)
    x = torch.randn(4, 9, generator=generator, requires_grad=True)
    out = linear_relu(layer, x)
    assert out.grad_fn is not None  # differentiable: the fused op has no derivative
    out.square().sum().backward()
    expected_x = x.detach().clone().requires_grad_(True)
    reference = nn.Linear(9, 6)
    reference.load_state_dict(layer.state_dict())
    F.relu(reference(expected_x)).square().sum().backward()
    torch.testing.assert_close(x.grad, expected_x.grad, rtol=0, atol=0)
    torch.testing.assert_close(layer.weight.grad, reference.weight.grad, rtol=0, atol=0)


def test_linear_relu_without_bias_and_under_compile():
    layer = weight_casts.Linear(5, 4, bias=False)
    x = torch.randn(3, 5)
    with torch.no_grad():
        torch.testing.assert_close(linear_relu(layer, x), F.relu(F.linear(x, layer.weight)), rtol=0, atol=0)
        biased = weight_casts.Linear(5, 4)
        compiled = torch.compile(lambda t: linear_relu(biased, t), backend="aot_eager", fullgraph=True)(x)
        torch.testing.assert_close(compiled, F.relu(biased(x)), rtol=0, atol=0)


def test_hooked_sees_module_and_global_hooks():
    layer = nn.Linear(2, 2)
    assert not hooked(layer)
    handle = layer.register_forward_hook(lambda m, a, out: None)
    assert hooked(layer)
    handle.remove()
    handle = torch.nn.modules.module.register_module_forward_pre_hook(lambda m, a: None)
    try:
        assert hooked(layer)
    finally:
        handle.remove()
    assert not hooked(layer)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32])
def test_linear_relu_on_the_gpu_matches_the_two_calls(dtype):
    """cuBLASLt's bias + ReLU epilogue against the two calls, at the 128^2 x 256 stage's MLP."""
    torch.manual_seed(fresh_seed())
    layer = weight_casts.Linear(256, 1024).cuda()
    x = torch.randn(1, 128, 128, 256, device="cuda", dtype=dtype)
    with torch.no_grad():
        fused = linear_relu(layer.to(dtype), x)
        expected = F.relu(F.linear(x, layer.weight, layer.bias))
    assert fused.dtype == dtype
    reference = F.relu(F.linear(x.double(), layer.weight.double(), layer.bias.double()))
    # both round one fp32 accumulator per element; the epilogue may pick another GEMM kernel
    tolerance = {torch.bfloat16: 1e-2, torch.float16: 2e-3, torch.float32: 1e-4}[dtype]
    torch.testing.assert_close(fused.double(), reference, rtol=tolerance, atol=tolerance * reference.abs().max().item())
    torch.testing.assert_close(fused, expected, rtol=tolerance, atol=tolerance * expected.abs().max().item())
