"""proj_residual_mlp: the reference against the eager module chain and autograd; the Triton kernel
(CPU interpreter here, the GPU under ``-m cuda``) against float64; autocast, dispatch, custom op,
torch.compile, errors. The Triton output buffer is NaN-filled before the kernel writes it."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import surge_ops
from surge_ops.proj_residual_mlp import triton as tail_triton
from surge_ops.proj_residual_mlp.op import dispatcher, proj_residual_mlp_forward
from surge_ops.proj_residual_mlp.reference import (
    BlockTailWeights, proj_residual_mlp_reference, proj_residual_mlp_reference_backward,
)
from ..slow import PARTS, part
from .kernel_checks import TOLERANCE, poisoned_allocations, rel_err, relu_kink_clearance
from .triton_bounds import bounds_checked, interpreter_builder

ALL_BACKENDS = ["torch", "triton"]


def backend_device(backend: str) -> str:
    reason = surge_ops.backends()["proj_residual_mlp"][backend]
    if reason is not None:
        pytest.skip(f"proj_residual_mlp backend {backend!r} unavailable: {reason}")
    return "cuda" if backend == "triton" and torch.cuda.is_available() else "cpu"


@pytest.fixture(autouse=True)
def poisoned_output():
    with poisoned_allocations():
        yield


class BlockTail(nn.Module):
    """The eager chain the op replaces, as NADBlock runs it (no norms, no LayerScale)."""

    def __init__(self, C: int, hidden: int):
        super().__init__()
        self.proj = nn.Linear(C, C)
        self.mlp = nn.Sequential(nn.Linear(C, hidden), nn.ReLU(), nn.Linear(hidden, C))

    def forward(self, attn, x):
        x = x + self.proj(attn)
        return x + self.mlp(x)

    def weights(self) -> BlockTailWeights:
        fc1, fc2 = self.mlp[0], self.mlp[2]
        return BlockTailWeights(self.proj.weight, self.proj.bias, fc1.weight, fc1.bias, fc2.weight, fc2.bias)


def make_case(lead, C, hidden, dtype=torch.float32, device="cpu"):
    module = BlockTail(C, hidden).to(device)
    with torch.no_grad():
        for p in module.parameters():  # biases large enough to matter, ReLU cutting about half
            p.add_(torch.randn_like(p) * 0.1)
    attn, x = (torch.randn(*lead, C, device=device, dtype=dtype) for _ in range(2))
    return module, attn, x


# How far from 0 every fc1 pre-activation is put, by the precision the layers compute in: a bf16
# pre-activation is off its float64 value by up to 0.05 at C = 128 (2000 draws of the stored-hidden
# case), and a bf16 bias rounds the shift added to it (|b| 2^-9); at 0.02 one draw in about 2000 kept
# a unit within 0.0196 of 0 that bf16 flipped (fc1's gradients 4x the tolerance off float64).
KINK_MARGIN = {torch.float32: 0.02, torch.bfloat16: 0.1}


def clear_the_relu_kink(module: BlockTail, attn, x, compute_dtype: torch.dtype = torch.float32) -> None:
    """Shifts each fc1 bias so that every pre-activation of these inputs is at least the margin of
    ``compute_dtype`` from 0 in float64 (kernel_checks.relu_kink_clearance)."""
    margin = KINK_MARGIN[compute_dtype]
    with torch.no_grad():
        y = x.double() + F.linear(attn.double(), module.proj.weight.double(), module.proj.bias.double())
        z = F.linear(y, module.mlp[0].weight.double(), module.mlp[0].bias.double()).reshape(-1, module.mlp[0].out_features)
        module.mlp[0].bias += relu_kink_clearance(z, margin).to(module.mlp[0].bias.dtype)


def make_exact_mask_case(lead, C, hidden, dtype=torch.float32, device="cpu"):
    """A case whose ReLU mask every precision computes exactly, for maps too large to clear the kink
    (at 2^18 tokens some fp32 pre-activation always lies within its rounding of 0, and each flipped
    unit moves a weight gradient by 1/512 of its norm, 1e-3 in all: far over fp32's 1e-5).

    attn, x and the proj / fc1 weights are ternary, {-1, 0, 1} times a power of two, so that
    ``8 y = 8 x + 8 proj(attn)`` is an integer under 64 (exact in bf16) and ``64 z`` an integer plus
    the fc1 bias's 0.5 (fc1's fp32 accumulation is exact and never 0): z's sign, hence the mask, is
    float64's in every dtype. fc2 and the incoming gradient, downstream of the mask, stay Gaussian."""
    gen = torch.Generator().manual_seed(torch.randint(2**31, ()).item())
    ternary = lambda *shape: torch.randint(-1, 2, shape, generator=gen).double()  # noqa: E731
    module = BlockTail(C, hidden).double()
    with torch.no_grad():
        # At most 48 nonzero inputs per proj output: |8 y| <= 8 + 48 + 1, an integer bf16 holds exactly.
        kept = torch.rand(C, C, generator=gen).argsort(dim=1) < 48
        module.proj.weight.copy_(torch.where(kept, ternary(C, C), 0) / 8)
        module.proj.bias.copy_(ternary(C) / 8)
        module.mlp[0].weight.copy_(ternary(hidden, C) / 8)
        module.mlp[0].bias.copy_((torch.randint(-16, 16, (hidden,), generator=gen) + 0.5).double() / 64)
        module.mlp[2].weight.normal_(0, hidden**-0.5, generator=gen)
        module.mlp[2].bias.normal_(0, 0.1, generator=gen)
    attn, x = ternary(*lead, C), ternary(*lead, C)
    return module.to(device), attn.to(device, dtype), x.to(device, dtype)


def assert_triton_backward_within(attn, x, weights, compute_dtype, tolerance):
    """Every gradient of the Triton backward against the reference backward in float64."""
    grad_out = torch.randn_like(x)
    got = tail_triton.BACKEND.backward(grad_out, attn, x, weights, compute_dtype)
    want = proj_residual_mlp_reference_backward(grad_out.double(), attn.double(), x.double(),
                                                weights.to(torch.float64), torch.float64)
    for name, g, w in zip(["attn", "x", *BlockTailWeights._fields], got, want):
        assert rel_err(g, w) < tolerance, name


def call(backend, attn, x, weights, **kwargs):
    return surge_ops.proj_residual_mlp(attn, x, *weights, backend=backend, **kwargs)


CASES = {
    # name: (leading dims, C, hidden); token counts not divisible by the interpreter's 16-row tile
    "nad-block-4x": ((2, 5, 7), 32, 128),
    "hidden-not-power-of-two": ((3, 11), 16, 80),
    "one-token": ((1,), 64, 256),
    "wide": ((1, 3, 6), 128, 512),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("backend", ALL_BACKENDS)
def test_forward_matches_float64(backend, case, dtype):
    device = backend_device(backend)
    lead, C, hidden = CASES[case]
    module, attn, x = make_case(lead, C, hidden, dtype, device)
    weights = module.weights().to(dtype)
    with torch.no_grad():
        got = call(backend, attn, x, weights)
        want = proj_residual_mlp_reference(attn.double(), x.double(), weights.to(torch.float64), torch.float64)
        eager = module.to(dtype)(attn, x)
    assert got.shape == x.shape and got.dtype == dtype
    assert rel_err(got, want) < TOLERANCE[dtype]
    # the same roundings as the eager chain: in bf16 its error is bf16's, not double it
    assert rel_err(got, eager) < TOLERANCE[dtype] / 2


@pytest.mark.parametrize("backend", ALL_BACKENDS)
def test_no_tokens_give_an_empty_output_and_zero_weight_gradients(backend):
    device = backend_device(backend)
    module, attn, x = make_case((2, 0, 5), 32, 128, device=device)
    params = list(module.weights())
    out = call(backend, attn.requires_grad_(), x, module.weights())
    assert out.shape == (2, 0, 5, 32)
    grads = torch.autograd.grad(out.sum(), [attn, *params])
    assert grads[0].shape == attn.shape and all((g == 0).all() for g in grads[1:])


@pytest.mark.parametrize("backend", ALL_BACKENDS)
def test_autocast_matches_the_module_chain(backend):
    """bf16 autocast with fp32 parameters: Linear operands in bf16, the fp32 stream stays fp32."""
    device = backend_device(backend)
    module, attn, x = make_case((2, 9), 32, 128, device=device)
    with torch.no_grad(), torch.autocast(device, dtype=torch.bfloat16):
        eager = module(attn, x)
        got = call(backend, attn.bfloat16(), x, module.weights())
    assert got.dtype == eager.dtype == torch.float32
    assert rel_err(got, eager) < 2e-3


@pytest.mark.parametrize("backend", ALL_BACKENDS)
def test_autocast_gradients_match_the_module_chain(backend):
    """A bf16-autocast training step: fp32 parameters get fp32 gradients close to the chain's."""
    device = backend_device(backend)
    module, attn, x = make_case((2, 3, 7), 32, 128, device=device)
    attn = attn.bfloat16()
    clear_the_relu_kink(module, attn, x, torch.bfloat16)
    x = x.requires_grad_()
    params = list(module.weights())
    with torch.autocast(device, dtype=torch.bfloat16):
        a = attn.clone().requires_grad_()
        eager_out, fused_out = module(a, x), call(backend, a, x, module.weights())
    grad_out = torch.randn_like(eager_out)
    eager = torch.autograd.grad(eager_out, [a, x, *params], grad_out)
    got = torch.autograd.grad(fused_out, [a, x, *params], grad_out)
    assert_grads_within_tolerance(got, eager, exact_grads(module, a, x, grad_out), torch.bfloat16)


def exact_grads(module, attn, x, grad_out):
    """float64 gradients of the chain w.r.t. (attn, x, weights...)."""
    exact = BlockTail(x.shape[-1], module.mlp[0].out_features).to(x.device).double()
    exact.load_state_dict(module.state_dict())
    leaves = [attn.detach().double().requires_grad_(), x.detach().double().requires_grad_(), *exact.weights()]
    return torch.autograd.grad(exact(*leaves[:2]), leaves, grad_out.double())


def assert_grads_within_tolerance(got, eager, exact, dtype):
    """Each gradient has the eager chain's dtype and is within the dtype's tolerance of float64 (with
    the ReLU kink cleared, bf16 errors here stay under 5e-3, the chain's own about the same)."""
    for name, g, e, x in zip(["attn", "x", *BlockTailWeights._fields], got, eager, exact):
        assert g.dtype == e.dtype, name
        assert rel_err(g, x) < TOLERANCE[dtype], (name, rel_err(g, x), rel_err(e, x))


def test_reference_backward_is_autograd_of_the_forward():
    module, attn, x = make_case((2, 3, 5), 16, 48, torch.float64)
    module.double()
    leaves = [t.detach().clone().requires_grad_() for t in (attn, x, *module.weights())]
    out = proj_residual_mlp_reference(leaves[0], leaves[1], BlockTailWeights(*leaves[2:]), torch.float64)
    grad_out = torch.randn_like(out)
    want = torch.autograd.grad(out, leaves, grad_out)
    got = proj_residual_mlp_reference_backward(grad_out, attn, x, module.weights(), torch.float64)
    for name, g, w in zip(["attn", "x", *BlockTailWeights._fields], got, want):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12, msg=name)


GRAD_CASES = {
    # name: (leading dims, C, hidden); the Triton weight-gradient kernel splits the rows into chunks
    # (here 1 chunk x 6 hidden slices, and 5 chunks of 16 rows, the last one of 6, x 1 slice)
    "slices": ((2, 4, 5), 32, 96),
    "chunks": ((7, 10), 16, 16),
    "stored-hidden": ((3, 7), 128, 160),  # C >= STORE_HIDDEN_FROM_WIDTH: weight gradients by matmul
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("case", GRAD_CASES)
@pytest.mark.parametrize("backend", ALL_BACKENDS)
def test_gradients_match_the_module_chain(backend, case, dtype):
    device = backend_device(backend)
    lead, C, hidden = GRAD_CASES[case]
    module, attn, x = make_case(lead, C, hidden, dtype, device)
    module.to(dtype)
    clear_the_relu_kink(module, attn, x, dtype)
    attn, x = attn.requires_grad_(), x.requires_grad_()
    grad_out = torch.randn_like(x)
    params = list(module.weights())
    eager = torch.autograd.grad(module(attn, x), [attn, x, *params], grad_out)
    got = torch.autograd.grad(call(backend, attn, x, module.weights()), [attn, x, *params], grad_out)
    assert_grads_within_tolerance(got, eager, exact_grads(module, attn, x, grad_out), dtype)


@pytest.mark.parametrize("backend", ALL_BACKENDS)
def test_narrow_stream_keeps_the_wide_gradient_for_proj(backend):
    """x in bf16 and attn in fp32 (so fp32 Linears, an fp32 stream): as in the chain, x's gradient is
    d y rounded to bf16, while proj's weight and bias gradients come from the fp32 d y."""
    device = backend_device(backend)
    module, attn, x = make_exact_mask_case((2, 5, 7), 32, 128, torch.float32, device)
    x = x.to(torch.bfloat16).requires_grad_()
    attn = attn.requires_grad_()
    module.float()
    params = list(module.weights())
    grad_out = torch.randn(x.shape, device=device)
    eager = torch.autograd.grad(module(attn, x), [attn, x, *params], grad_out)
    got = torch.autograd.grad(call(backend, attn, x, module.weights()), [attn, x, *params], grad_out)
    for name, g, w in zip(["attn", "x", *BlockTailWeights._fields], got, eager):
        assert g.dtype == w.dtype, name
        assert rel_err(g, w) < (2 * 2**-8 if name == "x" else 1e-5), name


@pytest.mark.parametrize("store_from", [16, 1024], ids=["stored-hidden", "weight-kernel"])
def test_both_weight_gradient_routes_match_float64(monkeypatch, store_from):
    """The Triton backward's two ways to the fc1 / fc2 weight gradients (the weight kernel's fp32
    partials, or matmuls on the hidden the row kernel wrote) give the same gradients."""
    backend_device("triton")
    monkeypatch.setattr(tail_triton, "STORE_HIDDEN_FROM_WIDTH", store_from)
    module, attn, x = make_exact_mask_case((2, 13, 11), 32, 96, torch.float32, backend_device("triton"))
    assert_triton_backward_within(attn, x, module.weights().to(torch.float32), torch.float32, TOLERANCE[torch.float32])


@pytest.mark.parametrize("backend", ALL_BACKENDS)
def test_custom_op_passes_opcheck(backend):
    device = backend_device(backend)
    module, attn, x = make_case((2, 3, 4), 16, 64, device=device)
    args = (attn.requires_grad_(), x.requires_grad_(), *(w.detach().requires_grad_() for w in module.weights()))
    torch.library.opcheck(proj_residual_mlp_forward, (*args, torch.float32, backend))


@pytest.mark.parametrize("backend", ALL_BACKENDS)
def test_compiled_block_tail_matches_eager(backend):
    """fullgraph=True: no graph break around the custom op (aot_eager on the CPU, inductor on a GPU)."""
    device = backend_device(backend)
    module, attn, x = make_case((2, 6, 5), 32, 128, device=device)

    def tail(attn, x):
        return call(backend, attn, x, module.weights()) * 2

    torch._dynamo.reset()
    compiled = torch.compile(tail, fullgraph=True, backend="inductor" if device == "cuda" else "aot_eager")
    leaves = [attn.requires_grad_(), x.requires_grad_()]
    want = tail(*leaves)
    got = compiled(*leaves)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    grad_out = torch.randn_like(want)
    for g, w in zip(torch.autograd.grad(got, leaves, grad_out), torch.autograd.grad(want, leaves, grad_out)):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)


def test_triton_refuses_what_it_cannot_run_and_says_why():
    module, attn, x = make_case((4,), 48, 192)
    reason = tail_triton.BACKEND.unsupported(attn, x, module.weights(), torch.float32)
    assert "width 48" in reason
    module, attn, x = make_case((4,), 32, 136)
    assert "multiple of 16" in tail_triton.BACKEND.unsupported(attn, x, module.weights(), torch.float32)


def test_unsupported_request_falls_back_with_a_warning():
    if surge_ops.backends()["proj_residual_mlp"]["triton"] is not None:
        pytest.skip("triton unavailable")
    module, attn, x = make_case((3,), 48, 192, device=backend_device("triton"))
    with pytest.warns(RuntimeWarning, match="width 48"), torch.no_grad():
        got = call("triton", attn, x, module.weights())
    torch.testing.assert_close(got, module(attn, x))


def test_cpu_auto_selection_uses_the_reference():
    module, attn, x = make_case((3,), 32, 128)
    chosen = dispatcher.select(None, attn, x, module.weights(), torch.float32)
    assert chosen.name == "torch"


@pytest.mark.parametrize("name, shape, match", [
    ("proj_weight", (32, 16), r"proj_weight must have shape \(32, 32\)"),
    ("fc1_bias", (127,), r"fc1_bias must have shape \(128,\)"),
    ("fc2_weight", (128, 32), r"fc2_weight must have shape \(32, 128\)"),
])
def test_wrong_weight_shapes_name_the_argument(name, shape, match):
    module, attn, x = make_case((3,), 32, 128)
    weights = module.weights()._replace(**{name: torch.zeros(shape)})
    with pytest.raises(ValueError, match=match):
        call("torch", attn, x, weights)


def test_other_bad_inputs_name_the_argument():
    module, attn, x = make_case((3,), 32, 128)
    with pytest.raises(ValueError, match="attn and x must have one shape"):
        call("torch", attn[:2], x, module.weights())
    with pytest.raises(TypeError, match="x must be a floating-point tensor"):
        call("torch", attn, x.long(), module.weights())
    with pytest.raises(TypeError, match="fc1_bias must be a torch.Tensor"):
        call("torch", attn, x, module.weights()._replace(fc1_bias=None))
    with pytest.raises(TypeError, match="fc1_weight must be a torch.Tensor"):
        call("torch", attn, x, module.weights()._replace(fc1_weight=None))
    with pytest.raises(ValueError, match=r"fc1_weight must be \[hidden, C = 32\] \(2-D\)"):
        call("torch", attn, x, module.weights()._replace(fc1_weight=torch.zeros(128)))
    with pytest.raises(ValueError, match="unknown backend='cudnn'"):
        call("cudnn", attn, x, module.weights())


def test_is_listed():
    assert set(surge_ops.backends()["proj_residual_mlp"]) == {"triton", "torch"}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_exact_mask_case_is_exact_until_the_relu(dtype):
    """make_exact_mask_case's promise: y and fc1's pre-activations are the same in dtype as in float64
    (so the ReLU mask is), none is 0, and ReLU cuts a fair share of the units."""
    module, attn, x = make_exact_mask_case((2, 9, 7), 256, 1024, dtype)
    w = module.weights()
    y64 = x.double() + F.linear(attn.double(), w.proj_weight, w.proj_bias)
    z64 = F.linear(y64, w.fc1_weight, w.fc1_bias)
    wd = w.to(dtype)
    y = (x + F.linear(attn, wd.proj_weight, wd.proj_bias)).to(dtype)
    z = F.linear(y, wd.fc1_weight, wd.fc1_bias)
    assert torch.equal(y.double(), y64)
    assert torch.equal(z > 0, z64 > 0) and (z64.abs() >= 0.5 / 64).all()
    assert 0.2 < (z64 > 0).double().mean() < 0.8


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("side, C", [(512, 64), (256, 128), (128, 256)])
def test_triton_at_the_nad_stage_shapes(side, C, dtype):
    """The stages the fused tail runs at in a 512 x 512 NAD (batch 1), forward and backward against
    float64 (bf16 weight gradients are sums over 2^14-2^18 tokens of rounded products: 2e-2), on
    inputs whose ReLU mask no rounding can change (make_exact_mask_case)."""
    if surge_ops.backends()["proj_residual_mlp"]["triton"] is not None:
        pytest.skip("triton unavailable")
    module, attn, x = make_exact_mask_case((1, side, side), C, 4 * C, dtype, "cuda")
    weights = module.weights().to(torch.float32)
    with torch.no_grad():
        got = call("triton", attn, x, weights)
        want = proj_residual_mlp_reference(attn.double(), x.double(), weights.to(torch.float64), torch.float64)
    assert rel_err(got, want) < TOLERANCE[dtype]
    assert_triton_backward_within(attn, x, weights, dtype, TOLERANCE[dtype] if dtype == torch.float32 else 2e-2)


def triton_kernels():
    import importlib

    return importlib.import_module("surge_ops.proj_residual_mlp.triton_kernels")


@pytest.mark.parametrize("C, hidden", [(16, 80), (32, 144), (64, 256), (128, 512), (256, 1024)])
def test_gpu_autotune_space_only_offers_tiles_that_cover_the_widths(C, hidden):
    """The GPU's autotuning space, pruned for a shape, keeps only exact tilings that fit the registers
    (the kernel has no masks along C or the hidden width)."""
    if surge_ops.backends()["proj_residual_mlp"]["triton"] is not None:
        pytest.skip("triton unavailable")
    kept = triton_kernels().gpu_configs(C, hidden)
    assert kept
    for config in kept:
        m, h, k = (config.kwargs[name] for name in ("BLOCK_M", "BLOCK_H", "BLOCK_K"))
        assert hidden % h == 0 and C % k == 0 and m * C <= triton_kernels().MAX_ACCUMULATOR


GPU_TILE_CASES = {
    # name: (leading dims, C, hidden); token counts smaller than and not divisible by every row tile
    "narrow": ((3, 7), 32, 128),
    "nad-stage-5": ((5, 11), 64, 256),
    "stored-hidden": ((2, 19), 128, 512),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16-on-fp32-weights"])
@pytest.mark.parametrize("tiles", PARTS)
@pytest.mark.parametrize("case", GPU_TILE_CASES)
def test_triton_with_every_gpu_tile_stays_in_bounds_and_matches_float64(case, dtype, tiles, monkeypatch):
    """Forward and backward with each tile the GPU may autotune to (and the weight-gradient kernel's
    GPU tile), interpreted with every load and store checked against the kernel's tensor arguments: an
    index past a tensor fails here before it is an illegal address on a GPU."""
    if surge_ops.backends()["proj_residual_mlp"]["triton"] is not None or interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter (the GPU runs these tiles under -m cuda)")
    tk = triton_kernels()
    monkeypatch.setattr(tk, "INTERPRET", False)  # weight_grad_tiles: the GPU's tile
    lead, C, hidden = GPU_TILE_CASES[case]
    module, attn, x = make_exact_mask_case(lead, C, hidden, dtype)
    weights = module.weights().to(torch.float32)
    grad_out = torch.randn_like(x)
    want = proj_residual_mlp_reference(attn.double(), x.double(), weights.to(torch.float64), torch.float64)
    want_grads = proj_residual_mlp_reference_backward(grad_out.double(), attn.double(), x.double(),
                                                      weights.to(torch.float64), torch.float64)
    grad_tolerance = TOLERANCE[dtype] if dtype == torch.float32 else 2e-2
    every_tile = tk.gpu_configs(C, hidden)
    assert len(every_tile) > 1  # the case is there to try several
    for tile in part(every_tile, tiles):
        for kernel in (tk.proj_residual_mlp_fwd, tk.proj_residual_mlp_bwd_rows):
            monkeypatch.setattr(kernel, "configs", [tile])
        with bounds_checked():
            out = tail_triton.BACKEND.forward(attn, x, weights, dtype)
            grads = tail_triton.BACKEND.backward(grad_out, attn, x, weights, dtype)
        assert rel_err(out, want) < TOLERANCE[dtype], tile
        for name, g, w in zip(["attn", "x", *BlockTailWeights._fields], grads, want_grads):
            assert rel_err(g, w) < grad_tolerance, (tile, name)


def test_bounds_checking_catches_an_index_past_a_tensor():
    """The check above can fail: the forward told of more rows than its tensors hold."""
    if surge_ops.backends()["proj_residual_mlp"]["triton"] is not None or interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter")
    tk = triton_kernels()
    module, attn, x = make_case((20,), 16, 80)
    w, out = [t.detach().contiguous() for t in module.weights()], torch.empty_like(x)
    launch = dict(C=16, HIDDEN=80, PRECISION="ieee", **tk.dtype_arguments(torch.float32, torch.float32))
    with bounds_checked():
        tk.proj_residual_mlp_fwd[(3,)](attn, x, out, *w, 20, 16, 16, 16, **launch)  # the rows there are
    with pytest.raises(Exception, match=r"outside every argument, the first 0 bytes past the end of \\?'A"), \
            bounds_checked():
        tk.proj_residual_mlp_fwd[(3,)](attn, x, out, *w, 48, 16, 16, 16, **launch)


@pytest.mark.parametrize("weights_form", ["bf16", "fp32", "fp32-in-kernel"])
def test_tile_probe_runs_one_tile_in_each_weight_form(weights_form, monkeypatch):
    """probe_tail_tiles.py (the GPU script that finds a faulting tile) on the CPU interpreter: each weight
    form runs the chosen tile and lands near float64. Near, not within 1e-2: on random bf16 inputs some
    ReLU units flip against float64 (see clear_the_relu_kink), a few % on the fc1 gradients; a kernel
    that wrote nothing gives NaN (poisoned buffers) and a wrong one errors of order 1."""
    if surge_ops.backends()["proj_residual_mlp"]["triton"] is not None or interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter")
    from . import probe_tail_tiles

    tk = triton_kernels()
    for kernel in (tk.proj_residual_mlp_fwd, tk.proj_residual_mlp_bwd_rows):
        monkeypatch.setattr(kernel, "configs", kernel.configs)  # restored after the probe sets them
    monkeypatch.setattr(tail_triton, "kernel_weights", tail_triton.kernel_weights)
    errors = probe_tail_tiles.run_one(side=5, width=32, tile_index=1, weights_form=weights_form, device="cpu")
    assert tk.proj_residual_mlp_bwd_rows.configs == [tk.gpu_configs(32, 128)[1]]
    assert set(errors) == {"out", "attn", "x", *BlockTailWeights._fields}
    assert max(errors.values()) < 0.15, errors
