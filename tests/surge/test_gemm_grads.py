"""``surge.models.gemm_grads``: the decoders' Linear and conv layers under 16-bit autocast,
differentiated with fp32-result GEMMs. Each forward is autocast's layer bit for bit; the gradients are
checked against float64 math on the rounded operands and against autograd's own. On a CPU the math runs with the
GEMMs' fallback (``_DEVICE_TYPES`` widened); the fp32-result GEMMs themselves on a GPU (``cuda``)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from surge.models import gemm_grads, weight_casts
from surge.models.convstack import ConvStackL
from surge.models.nad import NAD
from tests.seeding import fresh_seed

from .test_nad import random_features, randomize_, tiny_nad_kwargs

SIXTEEN_BIT = [torch.bfloat16, torch.float16]


@pytest.fixture
def on_the_cpu(monkeypatch):
    monkeypatch.setattr(gemm_grads, "_DEVICE_TYPES", ("cuda", "cpu"))


def differentiated_here(out: torch.Tensor, function: str = "_AutocastLinear") -> bool:
    """Whether ``out`` comes from this module's ``function`` (through the view back to the input's shape)."""
    fn = out.grad_fn
    if type(fn).__name__ == "ViewBackward0":
        fn = fn.next_functions[0][0]
    return type(fn).__name__ == f"{function}Backward"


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


CONVS = {
    # name: (layer, input shape, channels-last input)
    "conv3x3-nchw": (lambda: weight_casts.Conv2d(6, 10, 3, padding=1), (2, 6, 9, 7), False),
    "conv3x3-channels-last": (lambda: weight_casts.Conv2d(6, 10, 3, padding=1), (2, 6, 9, 7), True),
    "conv-stride2-groups": (lambda: weight_casts.Conv2d(8, 12, 3, stride=2, padding=1, groups=2), (1, 8, 11, 6), True),
    "conv-reflect-padding": (lambda: weight_casts.Conv2d(4, 5, 3, padding=1, padding_mode="reflect"), (2, 4, 6, 8), True),
    "conv1x1-no-bias": (lambda: weight_casts.Conv2d(7, 3, 1, bias=False), (1, 7, 5, 5), False),
    "conv-transpose2x2": (lambda: weight_casts.ConvTranspose2d(6, 4, 2, stride=2), (2, 6, 5, 3), True),
    "conv-transpose4x4-nchw": (lambda: weight_casts.ConvTranspose2d(5, 3, 4, stride=4), (1, 5, 3, 4), False),
}


def reference_layer(layer: nn.Module) -> nn.Module:
    """torch's own layer with ``layer``'s parameters (autograd differentiates it)."""
    kind = nn.ConvTranspose2d if isinstance(layer, nn.ConvTranspose2d) else nn.Conv2d
    ref = kind(layer.in_channels, layer.out_channels, layer.kernel_size, stride=layer.stride, padding=layer.padding,
               groups=layer.groups, bias=layer.bias is not None, padding_mode=layer.padding_mode)
    ref.load_state_dict(layer.state_dict())
    return ref


@pytest.mark.parametrize("dtype", SIXTEEN_BIT)
@pytest.mark.parametrize("case", CONVS, ids=list(CONVS))
def test_the_decoders_convs_against_autograd_and_float64(on_the_cpu, case, dtype):
    """``weight_casts.Conv2d`` / ``ConvTranspose2d`` in a 16-bit autocast training call: the forward is
    torch's autocast layer bit for bit; d x and d weight are autograd's (the same
    ``convolution_backward``), d bias an fp32 sum within fp32 rounding of the float64 sum of the
    rounded output gradient (autograd's is rounded to 16 bits)."""
    make, shape, channels_last = CONVS[case]
    generator = torch.Generator().manual_seed(fresh_seed(6))
    torch.manual_seed(fresh_seed(7))
    layer = make()
    ref = reference_layer(layer)
    x = torch.randn(shape, generator=generator)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_()
    with torch.autocast("cpu", dtype=dtype):
        out = layer(x)
        want = ref(x)
    assert differentiated_here(out, "_AutocastConv")
    assert out.dtype == dtype and torch.equal(out, want)
    grad = torch.randn(out.shape, generator=generator).to(dtype)
    params = [p for p in (layer.weight, layer.bias) if p is not None]
    ours = torch.autograd.grad(out, [x, *params], grad)
    theirs = torch.autograd.grad(want, [x, *ref.parameters()], grad)
    for name, got, autograd in zip(("x", "weight"), ours, theirs):
        assert got.dtype == torch.float32 and torch.equal(got, autograd), name
    if layer.bias is not None:
        exact = grad.double().sum((0, 2, 3))
        assert_close_to(ours[2], exact, dtype, False, grad.numel() // grad.shape[1], "bias")


def test_a_conv_that_does_not_apply_is_torchs(on_the_cpu):
    """String padding, an unbatched input, inference and no autocast: torch's layer, its autograd."""
    x = torch.randn(2, 4, 6, 6)
    same = weight_casts.Conv2d(4, 4, 3, padding="same")
    plain = weight_casts.Conv2d(4, 4, 3, padding=1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not differentiated_here(same(x), "_AutocastConv")
        assert not differentiated_here(plain(x[0]), "_AutocastConv")
        with torch.no_grad():
            assert plain(x).grad_fn is None
    assert not differentiated_here(plain(x), "_AutocastConv")


def test_a_convstack_training_step_matches_autograds(on_the_cpu, monkeypatch):
    """A small ConvStack-L-shaped decoder (batch 2, non-square maps) under bf16 autocast: every
    parameter's gradient with the GEMM-form conv and Linear backward within bf16 rounding of autograd's."""
    torch.manual_seed(fresh_seed(8))
    kwargs = dict(dim_in=[12, 2, 2], dim_out=[None, 5, 3], embed_dim=[16, 8, 8], depth=[2, 1, 1])
    model = ConvStackL(**kwargs)  # conv-transpose upsampling with 3x3 refines (the paper's), 3x3 res blocks
    randomize_(model)
    features = random_features(2, 5, 7, kwargs["dim_in"])

    def gradients():
        model.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            outputs = model(features)
        sum(o.float().square().mean() for o in outputs if o is not None).backward()
        return {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}

    ours = gradients()
    monkeypatch.setattr(gemm_grads, "_DEVICE_TYPES", ())
    theirs = gradients()
    assert ours.keys() == theirs.keys() and any(name.endswith("bias") for name in ours)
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


GPU_CONVS = {
    # name: (layer, input side, channels-last input): a 256^2 x 64 stage's refine conv, an upsampler
    "conv3x3-channels-last": (lambda: weight_casts.Conv2d(64, 64, 3, padding=1), 256, True),
    "conv3x3-nchw": (lambda: weight_casts.Conv2d(64, 64, 3, padding=1), 256, False),
    "conv-transpose2x2": (lambda: weight_casts.ConvTranspose2d(64, 32, 2, stride=2), 128, True),
}


@pytest.mark.cuda
@pytest.mark.parametrize("case", GPU_CONVS, ids=list(GPU_CONVS))
def test_the_convs_on_the_gpu(case):
    """The decoders' convs at stage shapes in bf16 on a GPU (cuDNN's input and weight gradients, the
    bias as a GEMM): d x and d weight within bf16 rounding of autograd's, d bias within fp32 sums of
    the float64 sum."""
    make, side, channels_last = GPU_CONVS[case]
    layer = make().cuda()
    ref = reference_layer(layer).cuda()
    generator = torch.Generator(device="cuda").manual_seed(fresh_seed(9))
    x = torch.randn(1, layer.in_channels, side, side, device="cuda", generator=generator)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_()
    with torch.autocast("cuda", dtype=torch.bfloat16):
        out = layer(x)
        want = ref(x)
    assert differentiated_here(out, "_AutocastConv") and torch.equal(out, want)
    grad = torch.randn(out.shape, device="cuda", generator=generator).to(torch.bfloat16)
    ours = torch.autograd.grad(out, [x, layer.weight, layer.bias], grad)
    theirs = torch.autograd.grad(want, [x, ref.weight, ref.bias], grad)
    for name, got, autograd in zip(("x", "weight"), ours, theirs):
        scale = autograd.abs().max().clamp_min(1e-12)
        assert float((got - autograd).abs().max() / scale) <= 2.0 ** -7, name
    assert_close_to(ours[2], grad.double().sum((0, 2, 3)), torch.bfloat16, False, grad.numel() // grad.shape[1], "bias")
