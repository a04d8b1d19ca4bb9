"""``surge.models.gemm_grads``: the decoders' Linear layers under 16-bit autocast, differentiated with
fp32-result GEMMs. Its forward is autocast's Linear bit for bit; its gradients are checked against
float64 math on the rounded operands and against autograd's own. On a CPU the math runs with the
GEMMs' fallback (``_DEVICE_TYPES`` widened); the fp32-result GEMMs themselves on a GPU (``cuda``)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from surge.models import gemm_grads, weight_casts
from surge.models.nad import NAD
from tests.seeding import fresh_seed

from .test_nad import random_features, randomize_, tiny_nad_kwargs

SIXTEEN_BIT = [torch.bfloat16, torch.float16]


@pytest.fixture
def on_the_cpu(monkeypatch):
    monkeypatch.setattr(gemm_grads, "_DEVICE_TYPES", ("cuda", "cpu"))


def differentiated_here(out: torch.Tensor) -> bool:
    """Whether ``out`` comes from this module's function (through the view back to the input's shape)."""
    fn = out.grad_fn
    if type(fn).__name__ == "ViewBackward0":
        fn = fn.next_functions[0][0]
    return type(fn).__name__ == "_AutocastLinearBackward"


def float64_gradients(x, weight, grad, dtype):
    """The three gradients in float64 from the operands rounded to ``dtype`` (what the GEMMs multiply)."""
    x_c, w_c, g = (t.detach().to(dtype).double() for t in (x, weight, grad))
    rows, g_rows = x_c.reshape(-1, x_c.shape[-1]), g.reshape(-1, g.shape[-1])
    return (g_rows @ w_c).view(x.shape), g_rows.T @ rows, g_rows.sum(0)


def assert_close_to(got, exact, dtype, rounded: bool, terms: int, name: str = ""):
    """Within one rounding to ``dtype`` of the exact value (``rounded``), else within fp32 sums of
    ``terms`` products; scaled by the value's size."""
    unit = 2.0 ** -8 if dtype == torch.bfloat16 else 2.0 ** -11
    tolerance = unit if rounded else 1e-6 * terms**0.5
    scale = exact.abs().max().clamp_min(1e-30)
    assert got.dtype == torch.float32 and got.shape == exact.shape, name
    error = float((got.double() - exact).abs().max() / scale)
    assert error <= tolerance, (name, error, tolerance)


@pytest.mark.parametrize("dtype", SIXTEEN_BIT)
@pytest.mark.parametrize("shape, out_features", [((2, 5, 7, 24), 40), ((37, 13), 7), ((1, 1, 3, 16), 48)])
def test_the_gradients_against_float64_and_autograd(on_the_cpu, dtype, shape, out_features):
    """Forward: autocast's Linear, bit for bit. Backward: d x and d weight within one rounding of the
    float64 products (the fallback rounds the GEMM to 16 bits as autograd does), d bias an fp32 sum;
    all beside autograd's gradients of the same autocast Linear."""
    generator = torch.Generator().manual_seed(fresh_seed(1))
    x = torch.randn(*shape, generator=generator, requires_grad=True)
    weight = torch.randn(out_features, shape[-1], generator=generator, requires_grad=True)
    bias = torch.randn(out_features, generator=generator, requires_grad=True)
    with torch.autocast("cpu", dtype=dtype):
        assert gemm_grads.applies(x, weight, bias)
        out = gemm_grads.linear(x, weight, bias)
        want = F.linear(x, weight, bias)
    assert out.dtype == dtype and torch.equal(out, want) and differentiated_here(out)
    grad = torch.randn(out.shape, generator=generator).to(dtype)
    ours = torch.autograd.grad(out, (x, weight, bias), grad)
    theirs = torch.autograd.grad(want, (x, weight, bias), grad)
    exact = float64_gradients(x, weight, grad, dtype)
    tokens = x.numel() // shape[-1]
    for name, got, autograd, truth, rounded in zip(("x", "weight", "bias"), ours, theirs, exact, (True, True, False)):
        assert_close_to(got, truth, dtype, rounded, tokens, name)
        assert_close_to(autograd, truth, dtype, True, tokens, f"autograd's {name}")  # right at this tolerance too


def test_what_is_not_asked_for_is_not_computed(on_the_cpu):
    """An input without gradient (the decoders' UV projections), a Linear without bias."""
    generator = torch.Generator().manual_seed(fresh_seed(2))
    x = torch.randn(6, 10, generator=generator)
    weight = torch.randn(4, 10, generator=generator, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = gemm_grads.linear(x, weight, None)
        assert torch.equal(out, F.linear(x, weight))
    out.float().sum().backward()
    assert x.grad is None and weight.grad is not None and weight.grad.dtype == torch.float32
    exact = float64_gradients(x, weight, torch.ones_like(out), torch.bfloat16)[1]
    assert_close_to(weight.grad, exact, torch.bfloat16, True, 6)


def test_it_applies_only_where_it_pays(on_the_cpu):
    x, weight, bias = torch.randn(3, 8), nn.Parameter(torch.randn(5, 8)), nn.Parameter(torch.randn(5))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert gemm_grads.applies(x, weight, bias) and gemm_grads.applies(x, weight, None)
        with torch.no_grad():
            assert not gemm_grads.applies(x, weight, bias)  # inference: the cached casts' path
        assert not gemm_grads.applies(x, weight.detach(), bias)  # a frozen layer
        assert not gemm_grads.applies(x[0], weight, bias)  # a 1-D input
        assert not gemm_grads.applies(x, nn.Parameter(weight.detach().double()), bias)
        assert not gemm_grads.applies(x, weight, nn.Parameter(bias.detach().half()))
    assert not gemm_grads.applies(x, weight, bias)  # no autocast: F.linear differentiates it exactly
    with torch.autocast("cpu", dtype=torch.bfloat16), gemm_grads.enabled(False):
        assert not gemm_grads.applies(x, weight, bias)
    with pytest.raises(TypeError, match="on must be a bool"), gemm_grads.enabled("no"):
        pass


def test_off_a_gpu_autograd_differentiates_the_layer():
    x, weight = torch.randn(3, 8), nn.Parameter(torch.randn(5, 8))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not gemm_grads.applies(x, weight, None)


@pytest.mark.parametrize("dtype", SIXTEEN_BIT)
def test_the_decoders_linear_takes_it_in_training(on_the_cpu, dtype):
    """``weight_casts.Linear``: the autocast Linear's output either way; its backward is this module's
    in a 16-bit autocast training call, autograd's otherwise."""
    generator = torch.Generator().manual_seed(fresh_seed(3))
    layer = weight_casts.Linear(12, 9)
    x = torch.randn(4, 3, 12, generator=generator)
    with torch.autocast("cpu", dtype=dtype):
        out = layer(x)
        assert differentiated_here(out)
        assert torch.equal(out, F.linear(x, layer.weight, layer.bias))
        with torch.no_grad():
            assert torch.equal(layer(x), out)
    assert not differentiated_here(layer(x))


def test_a_nad_training_step_matches_autograds(on_the_cpu, monkeypatch):
    """A tiny NAD (batch 2, heads > 1, non-square maps) under bf16 autocast: every parameter's
    gradient with the GEMM-form backward within bf16 rounding of autograd's (the bias sums are fp32
    where autograd's are rounded to bf16)."""
    torch.manual_seed(fresh_seed(4))
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch")
    randomize_(model)
    features = random_features(2, 5, 7, tiny_nad_kwargs()["dim_in"])

    def gradients():
        model.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            outputs = model(features)
        sum(o.float().square().mean() for o in outputs if o is not None).backward()
        return {name: p.grad.clone() for name, p in model.named_parameters()}

    ours = gradients()
    monkeypatch.setattr(gemm_grads, "_DEVICE_TYPES", ())
    theirs = gradients()
    assert ours.keys() == theirs.keys()
    for name, got in ours.items():
        want = theirs[name]
        scale = want.abs().max().clamp_min(1e-12)
        assert float((got - want).abs().max() / scale) <= 2.0 ** -7, name


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", SIXTEEN_BIT)
@pytest.mark.parametrize("tokens, width, out_features", [(512 * 512, 64, 64), (128 * 128, 256, 1024),
                                                         (32 * 32, 1024, 3072), (1000, 2, 37)])
def test_on_the_gpu_at_the_decoder_shapes(dtype, tokens, width, out_features):
    """The fp32-result GEMMs at the decoders' Linear shapes (the 512^2 stage's 64-wide layers, a
    128^2 block's fc1, a 32^2 block's qkv, a UV projection with an odd output width): each gradient
    within fp32 sums of the float64 products, tighter than autograd's rounded 16-bit results."""
    generator = torch.Generator(device="cuda").manual_seed(fresh_seed(5))
    x = torch.randn(1, tokens, width, device="cuda", generator=generator, requires_grad=True)
    weight = torch.randn(out_features, width, device="cuda", generator=generator, requires_grad=True)
    bias = torch.randn(out_features, device="cuda", generator=generator, requires_grad=True)
    with torch.autocast("cuda", dtype=dtype):
        assert gemm_grads.applies(x, weight, bias)
        out = gemm_grads.linear(x, weight, bias)
        assert torch.equal(out, F.linear(x, weight, bias))
    grad = torch.randn(out.shape, device="cuda", generator=generator).to(dtype)
    got = torch.autograd.grad(out, (x, weight, bias), grad)
    for name, value, exact, terms in zip(("x", "weight", "bias"), got, float64_gradients(x, weight, grad, dtype),
                                         (out_features, tokens, tokens)):
        assert_close_to(value, exact, dtype, False, terms, name)
