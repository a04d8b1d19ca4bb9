"""The Triton na2d_qknorm_rope (fused forward, backward) against the torch reference in float64.

Buffers the backend allocates are NaN-filled first; CPU cases run in Triton's interpreter."""

from __future__ import annotations

import warnings

import pytest
import torch

import surge_ops
from surge_ops._checks import neighborhood
from surge_ops.na2d import triton as na2d_triton
from surge_ops.qknorm_rope import triton as fused_triton
from surge_ops.qknorm_rope.reference import na2d_qknorm_rope_reference, na2d_qknorm_rope_reference_backward
from tests.seeding import fresh_seed
from ..slow import PARTS, part
from .kernel_checks import NAD_STAGES, assert_fused_within, fused_grad_errors, matmul_tf32, poisoned_allocations, rel_err
from .triton_bounds import bounds_checked, interpreter_builder

pytestmark = pytest.mark.skipif(
    na2d_triton.triton_unavailable() is not None, reason=str(na2d_triton.triton_unavailable())
)
requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.fixture(autouse=True)
def poisoned_buffers():
    with poisoned_allocations():
        yield


def make_inputs(B, X, Y, H, D, dtype, device="cpu", seed=0):
    gen = torch.Generator(device).manual_seed(fresh_seed(seed))
    qkv = torch.randn(B, X, Y, 3 * H * D, generator=gen, device=device, dtype=dtype) * 2 + 0.5
    params = [torch.randn(D, generator=gen, device=device, dtype=dtype) * scale + offset
              for scale, offset in ((0.5, 1.0), (0.3, 0.0), (0.5, 1.0), (0.3, 0.0))]
    return qkv, params


def check_against_reference(qkv, params, heads, kernel_size, dilation=1, rope=True, backend=fused_triton.BACKEND):
    nb = neighborhood(kernel_size, dilation, False, qkv.shape[1:3])
    D = qkv.shape[-1] // (3 * heads)
    args = (heads, nb, 1e-6, rope, D**-0.5)
    out, lse = backend.forward(qkv, params, *args)
    grad_out = torch.randn_like(out)
    grads = backend.backward(grad_out, qkv, params, out, lse, *args)

    qkv64, params64 = qkv.double(), [p.double() for p in params]
    ref_out, ref_lse = na2d_qknorm_rope_reference(qkv64, params64, *args)
    ref_grads = na2d_qknorm_rope_reference_backward(grad_out.double(), qkv64, params64, *args)
    errors = {"out": rel_err(out, ref_out), "lse": rel_err(lse, ref_lse), **fused_grad_errors(grads, ref_grads, rope)}
    assert all(g.shape == r.shape and g.dtype == qkv.dtype for g, r in zip(grads, ref_grads))
    assert out.shape == qkv.shape[:3] + (heads * D,) and out.dtype == qkv.dtype
    assert_fused_within(errors, qkv.dtype)


CPU_CASES = {
    # name: (B, X, Y, H, D, kernel_size, dilation, rope, dtype)
    "borders-batch-heads": (2, 11, 13, 2, 16, 5, 1, True, torch.float32),
    "even-kernel-dilation2": (1, 12, 10, 1, 32, 4, 2, True, torch.float32),
    "kernel-bigger-than-tile": (1, 10, 11, 1, 16, 9, 1, True, torch.float32),
    "no-rope": (1, 9, 11, 2, 16, 5, 1, False, torch.float32),
    "head-dim-64": (1, 9, 9, 1, 64, 5, 1, True, torch.float32),
    "bf16": (2, 11, 13, 2, 16, 5, 1, True, torch.bfloat16),
}


@pytest.mark.parametrize("case", CPU_CASES, ids=list(CPU_CASES))
def test_matches_reference(case):
    B, X, Y, H, D, kernel_size, dilation, rope, dtype = CPU_CASES[case]
    qkv, params = make_inputs(B, X, Y, H, D, dtype)
    check_against_reference(qkv, params, H, kernel_size, dilation, rope)


@pytest.mark.parametrize("case", ["borders-batch-heads", "kernel-bigger-than-tile", "no-rope", "bf16"])
def test_row_pass_then_tma_main_loop_matches_reference(case):
    """main_loop="tma": q and k normalised by the row kernel, then the TMA forward (interpreted here)."""
    B, X, Y, H, D, kernel_size, dilation, rope, dtype = CPU_CASES[case]
    qkv, params = make_inputs(B, X, Y, H, D, dtype)
    check_against_reference(qkv, params, H, kernel_size, dilation, rope, backend=fused_triton.TritonBackend("tma"))


def test_triton_tma_is_registered_and_refuses_dilation():
    from surge_ops.qknorm_rope.op import dispatcher

    backend = dispatcher.get("triton-tma")
    assert backend.main_loop == "tma"
    qkv, params = make_inputs(1, 8, 8, 1, 16, torch.float32)
    assert "dilation" in backend.unsupported(qkv, params, 1, neighborhood(3, 2, False, (8, 8)), 1e-6, True, 0.25)


def test_unknown_main_loop_is_refused():
    qkv, params = make_inputs(1, 8, 8, 1, 16, torch.float32)
    with pytest.raises(ValueError, match="main_loop"):
        fused_triton.TritonBackend("wgmma").forward(qkv, params, 1, neighborhood(3, 1, False, (8, 8)), 1e-6, True, 0.25)


@pytest.mark.parametrize("tiles", PARTS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32-fma-tiles", "bf16-tensor-core-tiles"])
def test_every_gpu_tile_stays_in_bounds_and_matches_float64(dtype, tiles, monkeypatch):
    """The fused forward (LayerNorm + RoPE on the key halo as it loads) and backward with each tile the
    GPU may autotune to, every interpreted load and store checked against the kernel's tensor arguments."""
    if interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter (the GPU runs these tiles under -m cuda)")
    from surge_ops.na2d import triton_kernels as tk

    B, X, Y, H, D, kernel_size = 1, 9, 11, 2, 16, 5  # borders, sizes no tile divides; batch is na2d's test
    qkv, params = make_inputs(B, X, Y, H, D, dtype)
    for tile in part(tk.FMA_TILES if dtype == torch.float32 else tk.TENSOR_CORE_TILES, tiles):
        for kernel, block_name in ((tk.na2d_fwd, "BLOCK_N"), (tk.na2d_bwd_dq, "BLOCK_N"), (tk.na2d_bwd_dkdv, "BLOCK_M")):
            monkeypatch.setattr(kernel, "configs", [tk._config(block_name, tile)])
        with bounds_checked():
            check_against_reference(qkv, params, H, kernel_size)


@pytest.mark.parametrize("row_programs,partial_rows", [(5, 2), (1, 64), (100, 4)],
                         ids=["blocks-left-over", "one-program", "a-program-a-block"])
def test_backward_row_programs_loop_over_row_blocks(row_programs, partial_rows, monkeypatch):
    """The backward row kernel's programs each loop over several row blocks (the last over fewer
    valid ones), and the sum kernel adds their partials in steps that leave some over: every load and
    store in bounds, every gradient against float64."""
    if interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter")
    monkeypatch.setattr(fused_triton, "ROW_PROGRAMS", row_programs)
    monkeypatch.setattr(fused_triton, "PARTIAL_ROWS_PER_STEP", partial_rows)
    B, X, Y, H, D = 2, 11, 13, 2, 16  # 572 rows: 18 blocks of 32, the last one partial
    qkv, params = make_inputs(B, X, Y, H, D, torch.float32, seed=3)
    with bounds_checked():
        check_against_reference(qkv, params, H, 5)


def test_parameters_of_other_dtypes_than_qkv_and_each_other():
    """Autocast hands the op bf16 qkv and fp32 LayerNorm parameters; a user may mix them further: each
    parameter's gradient comes back in its own dtype, q's and k's weights read as their own."""
    B, X, Y, H, D = 1, 9, 10, 2, 16
    qkv, params = make_inputs(B, X, Y, H, D, torch.bfloat16, seed=4)
    dtypes = (torch.float32, torch.bfloat16, torch.float16, torch.float32)
    params = [p.to(dtype) for p, dtype in zip(params, dtypes)]
    nb = neighborhood(5, 1, False, (X, Y))
    args = (H, nb, 1e-6, True, D**-0.5)
    out, lse = fused_triton.BACKEND.forward(qkv, params, *args)
    grad_out = torch.randn_like(out)
    grads = fused_triton.BACKEND.backward(grad_out, qkv, params, out, lse, *args)
    assert [g.dtype for g in grads] == [torch.bfloat16, *dtypes]
    qkv64, params64 = qkv.double(), [p.double() for p in params]
    ref_out, _ = na2d_qknorm_rope_reference(qkv64, params64, *args)
    ref_grads = na2d_qknorm_rope_reference_backward(grad_out.double(), qkv64, params64, *args)
    errors = {"out": rel_err(out, ref_out), **fused_grad_errors(grads, ref_grads, True)}
    assert_fused_within(errors, torch.bfloat16)


@pytest.mark.parametrize("dtype, handed_on", [(torch.bfloat16, torch.bfloat16), (torch.float16, torch.float32),
                                               (torch.float32, torch.float32)], ids=["bf16", "fp16", "fp32"])
def test_the_normalised_gradients_keep_bf16_and_fp32_range(dtype, handed_on, monkeypatch):
    """Between the na2d backward and the LayerNorm backward the gradients of the normalised q and k
    are bf16 for bf16 (half the bytes), fp32 for fp16 (they can pass fp16's range where d qkv does
    not: q's spread scales them) and fp32."""
    seen = []
    original = na2d_triton.backward
    monkeypatch.setattr(na2d_triton, "backward", lambda *a, grads, **kw: seen.append(grads[0].dtype) or original(
        *a, grads=grads, **kw))
    qkv, params = make_inputs(1, 7, 9, 1, 16, dtype, seed=5)
    args = (1, neighborhood(5, 1, False, (7, 9)), 1e-6, True, 0.25)
    out, lse = fused_triton.BACKEND.forward(qkv, params, *args)
    grads = fused_triton.BACKEND.backward(torch.randn_like(out), qkv, params, out, lse, *args)
    assert seen == [handed_on] and all(bool(g.isfinite().all()) for g in grads)


def test_public_op_autograd():
    H, D = 2, 16
    qkv, params = make_inputs(1, 9, 10, H, D, torch.float32, seed=2)
    leaves = [t.clone().requires_grad_() for t in (qkv, *params)]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        out = surge_ops.na2d_qknorm_rope(*leaves, heads=H, kernel_size=5, backend="triton")
    grad_out = torch.randn_like(out)
    out.backward(grad_out)
    nb = neighborhood(5, 1, False, (9, 10))
    args = (H, nb, 1e-6, True, D**-0.5)
    ref_out, _ = na2d_qknorm_rope_reference(qkv.double(), [p.double() for p in params], *args)
    ref_grads = na2d_qknorm_rope_reference_backward(grad_out.double(), qkv.double(), [p.double() for p in params], *args)
    assert rel_err(out.detach(), ref_out) < 1e-5
    for leaf, ref in zip(leaves, ref_grads):
        assert rel_err(leaf.grad, ref) < 1e-5




@pytest.mark.cuda
@requires_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("side,heads", NAD_STAGES, ids=[f"{s}x{s}x{h}" for s, h in NAD_STAGES])
def test_nad_stage_shapes_cuda(side, heads, dtype):
    qkv, params = make_inputs(1, side, side, heads, 64, dtype, device="cuda", seed=side)
    with matmul_tf32(False):
        check_against_reference(qkv, params, heads, 9)


@pytest.mark.cuda
@pytest.mark.skipif(not (torch.cuda.is_available() and torch.cuda.get_device_capability()[0] >= 9),
                    reason="needs a Hopper GPU")
@pytest.mark.parametrize("side,heads", NAD_STAGES, ids=[f"{s}x{s}x{h}" for s, h in NAD_STAGES])
def test_nad_stage_shapes_tma_main_loop_cuda(side, heads):
    qkv, params = make_inputs(1, side, side, heads, 64, torch.bfloat16, device="cuda", seed=side)
    check_against_reference(qkv, params, heads, 9, backend=fused_triton.TritonBackend("tma"))
