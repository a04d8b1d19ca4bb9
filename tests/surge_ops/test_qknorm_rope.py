"""The torch reference of na2d_qknorm_rope against independent compositions: F.layer_norm + a
RoPE written out channel pair by channel pair + natten.na2d, and timm's RoPE and LayerNorm."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
import torch.nn.functional as F

from surge_ops._checks import neighborhood
from surge_ops.na2d.reference import na2d_reference
from surge_ops.qknorm_rope.reference import na2d_qknorm_rope_reference, na2d_qknorm_rope_reference_backward
from tests.seeding import fresh_seed
from .kernel_checks import rel_err


def make_inputs(B, X, Y, H, D, dtype=torch.float32, seed=0):
    gen = torch.Generator().manual_seed(fresh_seed(seed))
    qkv = torch.randn(B, X, Y, 3 * H * D, generator=gen, dtype=dtype) * 2 + 0.5
    params = [torch.randn(D, generator=gen, dtype=dtype) * scale + offset for scale, offset in
              ((0.5, 1.0), (0.3, 0.0), (0.5, 1.0), (0.3, 0.0))]
    return qkv, params


def literal_rope(x: torch.Tensor, temperature: float) -> torch.Tensor:
    """The rotation of DESIGN.md section 2, one channel pair at a time, in float64."""
    B, X, Y, H, D = x.shape
    bands = D // 4
    x = x.double()
    out = torch.empty_like(x)
    rows = torch.arange(X, dtype=torch.float64)[:, None, None].expand(X, Y, 1)
    cols = torch.arange(Y, dtype=torch.float64)[None, :, None].expand(X, Y, 1)
    for p in range(D // 2):
        band = p % bands
        angle = (rows if p < bands else cols) * temperature ** (-band / bands)
        x0, x1 = x[..., 2 * p], x[..., 2 * p + 1]
        out[..., 2 * p] = x0 * angle.cos() - x1 * angle.sin()
        out[..., 2 * p + 1] = x1 * angle.cos() + x0 * angle.sin()
    return out


def composed(qkv, params, heads, kernel_size, dilation, attend):
    B, X, Y, C = qkv.shape
    D = C // (3 * heads)
    q, k, v = qkv.double().view(B, X, Y, 3, heads, D).unbind(3)
    qw, qb, kw, kb = (p.double() for p in params)
    temperature = max(1.0, (dilation * (kernel_size - 1) + 1) / math.pi)
    q = literal_rope(F.layer_norm(q, (D,), qw, qb, 1e-6), temperature)
    k = literal_rope(F.layer_norm(k, (D,), kw, kb, 1e-6), temperature)
    return attend(q, k, v.contiguous()).flatten(-2)


CASES = [(2, 11, 13, 2, 16, 5, 1), (1, 12, 10, 1, 32, 4, 2), (1, 9, 9, 2, 64, 9, 1)]


@pytest.mark.parametrize("B,X,Y,H,D,kernel_size,dilation", CASES)
def test_reference_matches_layernorm_rope_natten(B, X, Y, H, D, kernel_size, dilation):
    natten = pytest.importorskip("natten")
    qkv, params = make_inputs(B, X, Y, H, D)
    nb = neighborhood(kernel_size, dilation, False, (X, Y))
    out, _ = na2d_qknorm_rope_reference(qkv, params, H, nb, 1e-6, True, D**-0.5)

    def natten_attend(q, k, v):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return natten.na2d(q.float(), k.float(), v.float(), kernel_size=kernel_size, dilation=dilation)

    expected = composed(qkv, params, H, kernel_size, dilation, natten_attend)
    assert rel_err(out, expected) < 1e-5


def test_reference_backward_matches_autograd():
    """The written-out chain rule vs autograd through the composition, both in float64 (but the
    reference's RoPE tables are fp32, as timm's, hence 1e-6 rather than float64 rounding)."""
    B, X, Y, H, D, kernel_size, dilation = 1, 10, 11, 2, 16, 5, 2
    qkv, params = make_inputs(B, X, Y, H, D, dtype=torch.float64, seed=3)
    nb = neighborhood(kernel_size, dilation, False, (X, Y))
    leaves = [t.clone().requires_grad_() for t in (qkv, *params)]
    expected = composed(leaves[0], leaves[1:], H, kernel_size, dilation,
                        lambda q, k, v: na2d_reference(q, k, v, nb, D**-0.5)[0])
    grad_out = torch.randn_like(expected)
    expected_grads = torch.autograd.grad(expected, leaves, grad_out)
    grads = na2d_qknorm_rope_reference_backward(grad_out, qkv, params, H, nb, 1e-6, True, D**-0.5)
    for name, g, e in zip(("qkv", "q_weight", "q_bias", "k_weight", "k_bias"), grads, expected_grads):
        assert rel_err(g, e) < 1e-6, name


def test_reference_matches_timm():
    timm_layers = pytest.importorskip("timm.layers")
    B, X, Y, H, D, kernel_size = 1, 9, 12, 2, 32, 7
    qkv, params = make_inputs(B, X, Y, H, D, seed=5)
    nb = neighborhood(kernel_size, 1, False, (X, Y))
    out, _ = na2d_qknorm_rope_reference(qkv, params, H, nb, 1e-6, True, D**-0.5)

    rope = timm_layers.RotaryEmbeddingCat(dim=D, temperature=max(1.0, kernel_size / math.pi), in_pixels=False)
    embed = rope.get_embed(shape=[X, Y])  # [X * Y, 2 D]: sin then cos

    def norm_rope(x, weight, bias):
        norm = timm_layers.LayerNorm(D, eps=1e-6)
        with torch.no_grad():
            norm.weight.copy_(weight)
            norm.bias.copy_(bias)
            tokens = norm(x).reshape(B, X * Y, H, D).transpose(1, 2)  # [B, H, N, D]
            rotated = timm_layers.apply_rot_embed_cat(tokens, embed, half=False)
        return rotated.transpose(1, 2).reshape(B, X, Y, H, D)

    q, k, v = qkv.view(B, X, Y, 3, H, D).unbind(3)
    q, k = norm_rope(q, *params[:2]), norm_rope(k, *params[2:])
    expected, _ = na2d_reference(q.double(), k.double(), v.double(), nb, D**-0.5)
    assert rel_err(out, expected.flatten(-2)) < 1e-5


def test_module_parameters_take_the_plain_eager_path(monkeypatch):
    """The NAD passes its LayerNorm nn.Parameters: those calls must bypass the custom op too."""
    import surge_ops
    from surge_ops.qknorm_rope import op as fused_op

    calls = []
    custom_op = fused_op.na2d_qknorm_rope_forward
    monkeypatch.setattr(fused_op, "na2d_qknorm_rope_forward", lambda *args: calls.append(args) or custom_op(*args))
    qkv, params = make_inputs(1, 8, 9, 2, 16)
    norm = [torch.nn.Parameter(p) for p in params]
    out = surge_ops.na2d_qknorm_rope(qkv, *norm, heads=2, kernel_size=5, backend="torch")
    out.sum().backward()
    assert calls == [] and all(p.grad is not None for p in norm)


def test_plain_eager_path_matches_the_custom_op():
    """Eager calls bypass the custom op (autograd through EagerQkNormRope): same outputs and gradients."""
    import surge_ops
    from surge_ops.qknorm_rope.op import na2d_qknorm_rope_forward

    qkv, params = make_inputs(2, 9, 10, 2, 16, torch.float64)
    grad = torch.randn(2, 9, 10, 32, dtype=torch.float64)
    eager = [t.clone().requires_grad_() for t in (qkv, *params)]
    out = surge_ops.na2d_qknorm_rope(*eager, heads=2, kernel_size=5, dilation=(1, 2), backend="torch")
    out.backward(grad)
    op = [t.clone().requires_grad_() for t in (qkv, *params)]
    ref, _ = na2d_qknorm_rope_forward(*op, 2, [5, 5], [1, 2], 1e-6, True, 16**-0.5, "torch")
    ref.backward(grad)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    for a, b in zip(eager, op):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-12, atol=1e-12)


def test_torch_compile_fullgraph_traces_the_custom_op():
    """torch.compile goes through the custom op (fake + autograd registrations; eager calls bypass it)
    and matches eager in value and gradient. aot_eager: no C++ compiler needed on a CPU."""
    import surge_ops

    qkv, params = make_inputs(1, 8, 9, 2, 16, torch.float64)

    def attend(x, *p):
        return surge_ops.na2d_qknorm_rope(x, *p, heads=2, kernel_size=5, backend="torch").square().sum()

    torch._dynamo.reset()
    compiled = torch.compile(attend, fullgraph=True, backend="aot_eager")
    results = []
    for fn in (attend, compiled):
        leaves = [t.clone().requires_grad_() for t in (qkv, *params)]
        value = fn(*leaves)
        results.append((value, torch.autograd.grad(value, leaves)))
    (want, want_grads), (got, got_grads) = results
    torch.testing.assert_close(got, want, rtol=1e-12, atol=0)
    for a, b in zip(got_grads, want_grads):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_cuda_backend_frequencies_are_the_reference_tables():
    """The CUDA kernels rotate by rope_frequencies(...) bands; they must be the reference's angles."""
    from surge_ops.qknorm_rope.cuda import rope_frequencies
    from surge_ops.qknorm_rope.rope import rope_tables

    nb = neighborhood((7, 9), (2, 1), False, (20, 20))
    freqs = rope_frequencies(nb, 32, torch.device("cpu"))
    assert rope_frequencies(nb, 32, torch.device("cpu")) is freqs  # cached
    sin, _ = rope_tables(5, 6, 32, max((7 - 1) * 2 + 1, 9) / math.pi, "cpu")
    x, y = torch.meshgrid(torch.arange(5.0), torch.arange(6.0), indexing="ij")
    angles = torch.cat([x[..., None] * freqs, y[..., None] * freqs], -1).repeat_interleave(2, -1)
    torch.testing.assert_close(angles.sin(), sin, rtol=0, atol=0)
