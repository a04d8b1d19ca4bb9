"""The Triton na2d kernels against the torch reference run in float64.

On the CPU the kernels run in Triton's interpreter (tests/conftest.py switches it on), so the
shapes are small; the ``cuda`` tests repeat the comparison at the NAD decoder's stage shapes.
Every buffer the backend allocates is filled with NaN first, so an element the kernels fail to
write shows up as NaN.
"""

from __future__ import annotations

import warnings

import pytest
import torch

import surge_ops
from surge_ops._checks import neighborhood
from surge_ops.na2d import triton as na2d_triton
from surge_ops.na2d.reference import na2d_reference, na2d_reference_backward
from tests.seeding import fresh_seed
from ..slow import PARTS, part
from .kernel_checks import NAD_STAGES, TOLERANCE, matmul_tf32, poisoned_allocations, rel_err  # noqa: F401
from .triton_bounds import bounds_checked, interpreter_builder

pytestmark = pytest.mark.skipif(
    na2d_triton.triton_unavailable() is not None, reason=str(na2d_triton.triton_unavailable())
)
requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.fixture(autouse=True)
def poisoned_buffers():
    with poisoned_allocations():
        yield


def make_inputs(B, X, Y, H, D, dtype, device="cpu", kv_heads=None, seed=0):
    gen = torch.Generator(device).manual_seed(fresh_seed(seed))
    q = torch.randn(B, X, Y, H, D, generator=gen, device=device, dtype=dtype)
    kv_shape = (B, X, Y, kv_heads or H, D)
    k = torch.randn(kv_shape, generator=gen, device=device, dtype=dtype)
    v = torch.randn(kv_shape, generator=gen, device=device, dtype=dtype)
    return q, k, v


def check_against_reference(q, k, v, kernel_size, dilation=1, is_causal=False, scale=None):
    """Forward (out, lse) and backward (dq, dk, dv) of the Triton backend vs the float64 reference."""
    nb = neighborhood(kernel_size, dilation, is_causal, q.shape[1:3])
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    tol = TOLERANCE[q.dtype]
    out, lse = na2d_triton.BACKEND.forward(q, k, v, nb, scale)
    grad_out = torch.randn_like(out)
    grads = na2d_triton.BACKEND.backward(grad_out, q, k, v, out, lse, nb, scale)

    q64, k64, v64 = (t.double() for t in (q, k, v))
    ref_out, ref_lse = na2d_reference(q64, k64, v64, nb, scale)
    ref_grads = na2d_reference_backward(grad_out.double(), q64, k64, v64, nb, scale)
    errors = {"out": rel_err(out, ref_out), "lse": rel_err(lse, ref_lse)}
    errors.update({name: rel_err(g, r) for name, g, r in zip(("dq", "dk", "dv"), grads, ref_grads)})
    assert out.dtype == q.dtype and lse.dtype == torch.float32
    assert all(g.shape == t.shape and g.dtype == t.dtype for g, t in zip(grads, (q, k, v)))
    assert max(errors.values()) < tol, errors


CPU_CASES = {
    # name: (B, X, Y, H, kv_heads, D, kernel_size, dilation, is_causal, dtype)
    "borders-nonsquare-batch": (2, 11, 13, 2, 2, 16, 5, 1, False, torch.float32),
    "even-kernel-dilation2-gqa": (1, 12, 10, 2, 1, 32, 4, 2, False, torch.float32),
    "kernel13-bigger-than-tile": (1, 14, 15, 1, 1, 16, 13, 1, False, torch.float32),
    "per-axis-kernel-dilation": (1, 13, 17, 2, 2, 16, (3, 6), (3, 2), False, torch.float32),
    "causal-one-axis": (1, 9, 10, 2, 2, 16, 3, (1, 2), (True, False), torch.float32),
    "head-dim-64": (1, 9, 10, 1, 1, 64, 7, 1, False, torch.float32),
    "bf16-dilation": (2, 11, 13, 2, 2, 16, 5, (2, 1), False, torch.bfloat16),
    "fp16": (1, 10, 9, 2, 2, 32, 3, 1, False, torch.float16),
}


@pytest.mark.parametrize("case", CPU_CASES, ids=list(CPU_CASES))
def test_matches_reference(case):
    B, X, Y, H, kv_heads, D, kernel_size, dilation, causal, dtype = CPU_CASES[case]
    q, k, v = make_inputs(B, X, Y, H, D, dtype, kv_heads=kv_heads)
    check_against_reference(q, k, v, kernel_size, dilation, causal)


# B, X, Y, H, kv_heads, D, kernel_size, dilation, is_causal: borders on both axes, sizes no tile
# divides, a kernel as wide as the smallest tile plus one, dilation on one axis, GQA, batch 2
GPU_TILE_CASE = (2, 13, 11, 2, 1, 16, 5, (1, 2), False)


@pytest.mark.parametrize("tiles", PARTS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32-fma-tiles", "bf16-tensor-core-tiles"])
def test_every_gpu_tile_stays_in_bounds_and_matches_float64(dtype, tiles, monkeypatch):
    """Forward and backward with each tile the GPU may autotune to for this dtype, interpreted with every
    load and store checked against the kernel's tensor arguments: an index past a tensor fails here
    before it is an illegal address on a GPU."""
    if interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter (the GPU runs these tiles under -m cuda)")
    from surge_ops.na2d import triton_kernels as tk

    B, X, Y, H, kv_heads, D, kernel_size, dilation, causal = GPU_TILE_CASE
    q, k, v = make_inputs(B, X, Y, H, D, dtype, kv_heads=kv_heads)
    for tile in part(tk.FMA_TILES if dtype == torch.float32 else tk.TENSOR_CORE_TILES, tiles):
        for kernel, block_name in ((tk.na2d_fwd, "BLOCK_N"), (tk.na2d_bwd_dq, "BLOCK_N"), (tk.na2d_bwd_dkdv, "BLOCK_M")):
            monkeypatch.setattr(kernel, "configs", [tk._config(block_name, tile)])
        with bounds_checked():
            check_against_reference(q, k, v, kernel_size, dilation, causal)


def test_strided_inputs_and_zero_scale():
    """Views that skip channels (as q, k, v inside a packed qkv do), and scale=0 (uniform weights)."""
    packed = torch.randn(1, 9, 11, 3, 2, 16)
    q, k, v = packed.unbind(3)
    check_against_reference(q, k, v, 5)
    check_against_reference(q, k, v, 3, scale=0.0)


def test_public_op_autograd_and_compile():
    """Through surge_ops.na2d: no fallback warning, autograd reaches q, k, v, torch.compile traces it."""
    q, k, v = (t.requires_grad_() for t in make_inputs(1, 9, 10, 2, 16, torch.float32, seed=1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        out = surge_ops.na2d(q, k, v, kernel_size=5, backend="triton")
    out.square().sum().backward()
    nb = neighborhood(5, 1, False, q.shape[1:3])
    ref = na2d_reference(q.detach().double(), k.detach().double(), v.detach().double(), nb, 16**-0.5)[0]
    assert rel_err(out.detach(), ref) < 1e-5
    ref_grads = na2d_reference_backward(2 * ref, *(t.detach().double() for t in (q, k, v)), nb, 16**-0.5)
    for t, r in zip((q, k, v), ref_grads):
        assert rel_err(t.grad, r) < 1e-5

    compiled = torch.compile(lambda a, b, c: surge_ops.na2d(a, b, c, 5, backend="triton") * 2, fullgraph=True,
                             backend="aot_eager")
    assert rel_err(compiled(q.detach(), k.detach(), v.detach()), 2 * ref) < 1e-5


def test_refuses_what_it_cannot_run():
    backend = na2d_triton.BACKEND
    q = torch.randn(1, 8, 8, 1, 24)
    assert "head_dim" in backend.unsupported(q, q, q, neighborhood(3, 1, False, (8, 8)), 1.0)
    big = torch.randn(1, 16, 16, 1, 16)
    assert "kernel_size" in backend.unsupported(big, big, big, neighborhood(15, 1, False, (16, 16)), 1.0)
    from surge_ops.na2d.op import dispatcher

    with pytest.warns(RuntimeWarning, match="head_dim 24"):
        assert dispatcher.select("triton", q, q, q, neighborhood(3, 1, False, (8, 8)), 1.0).name != "triton"




@pytest.mark.cuda
@requires_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("side,heads", NAD_STAGES, ids=[f"{s}x{s}x{h}" for s, h in NAD_STAGES])
def test_nad_stage_shapes_cuda(side, heads, dtype):
    q, k, v = make_inputs(1, side, side, heads, 64, dtype, device="cuda", seed=side)
    with matmul_tf32(False):
        check_against_reference(q, k, v, 9)


def test_automatic_selection_never_picks_the_interpreter():
    """backend=None on CPU tensors takes natten or the reference, even with TRITON_INTERPRET=1."""
    from surge_ops.na2d.op import dispatcher

    q = torch.randn(1, 8, 8, 1, 16)
    nb = neighborhood(3, 1, False, (8, 8))
    assert dispatcher.select(None, q, q, q, nb, 1.0).name != "triton"
    assert dispatcher.select("triton", q, q, q, nb, 1.0).name == "triton"
