"""The Hopper (TMA + wgmma) main loop of the Triton na2d forward and backward against the float64
reference.

On the CPU the kernel runs in Triton's interpreter, which executes its tensor-descriptor loads and
stores (zero fill outside the tensor included); every tile the GPU may autotune to runs
bounds-checked, the persistent ones included. Outputs come from NaN-poisoned buffers, so an element
the kernel fails to write is a NaN. The ``cuda`` tests repeat the comparison at the NAD stage shapes.
"""

from __future__ import annotations

import pytest
import torch

import surge_ops
from surge_ops._checks import neighborhood
from surge_ops.na2d import triton as na2d_triton
from surge_ops.na2d.reference import na2d_reference, na2d_reference_backward
from .kernel_checks import NAD_STAGES, TF32_EXACT_BELOW, TF32_TOLERANCE, TOLERANCE, matmul_tf32, poisoned_allocations, rel_err
from .test_na2d_triton import make_inputs
from .triton_bounds import bounds_checked, interpreter_builder

pytestmark = pytest.mark.skipif(
    na2d_triton.triton_unavailable() is not None, reason=str(na2d_triton.triton_unavailable())
)
requires_hopper = pytest.mark.skipif(
    not (torch.cuda.is_available() and torch.cuda.get_device_capability()[0] >= 9), reason="needs a Hopper GPU"
)
interpreted = pytest.mark.skipif(interpreter_builder() is None, reason="runs the kernel in Triton's interpreter")


@pytest.fixture(autouse=True)
def poisoned_buffers():
    with poisoned_allocations():
        yield


def tma_forward(q, k, v, kernel_size, is_causal=False, scale=None, out=None):
    nb = neighborhood(kernel_size, 1, is_causal, q.shape[1:3])
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    if out is not None:
        out.fill_(float("nan"))
    return na2d_triton.forward(q, k, v, nb, scale, out=out, main_loop="tma"), nb, scale


def errors_against_float64(q, k, v, kernel_size, is_causal=False, scale=None, out=None, grads=None):
    """rel_err of out, lse and (with the TMA backward) dq, dk, dv; ``grads`` may give the gradient
    buffers (strided views, as the fused core's packed dqkv)."""
    (out, lse), nb, scale = tma_forward(q, k, v, kernel_size, is_causal, scale, out)
    q64, k64, v64 = (t.double() for t in (q, k, v))
    ref_out, ref_lse = na2d_reference(q64, k64, v64, nb, scale)
    assert out.dtype == q.dtype and lse.dtype == torch.float32 and lse.shape == q.shape[:4]
    errors = {"out": rel_err(out, ref_out), "lse": rel_err(lse, ref_lse)}
    grad_out = torch.randn_like(out)
    if grads is not None:
        for g in grads:
            g.fill_(float("nan"))
    dq, dk, dv = na2d_triton.backward(grad_out, q, k, v, out, lse, nb, scale, grads=grads, main_loop="tma")
    ref_grads = na2d_reference_backward(grad_out.double(), q64, k64, v64, nb, scale)
    assert all(g.shape == t.shape for g, t in zip((dq, dk, dv), (q, k, v)))
    errors.update({name: rel_err(g, r) for name, g, r in zip(("dq", "dk", "dv"), (dq, dk, dv), ref_grads)})
    return errors


CPU_CASES = {
    # name: (B, X, Y, H, kv_heads, D, kernel_size, is_causal, dtype)
    "borders-nonsquare-batch-gqa": (2, 13, 11, 2, 1, 16, 5, False, torch.float32),
    "k9-nad-window": (1, 20, 19, 1, 1, 32, 9, False, torch.float32),
    "k13-bands-of-4-rows": (1, 15, 14, 1, 1, 16, 13, False, torch.float32),
    "even-per-axis-kernel": (1, 10, 12, 2, 2, 16, (4, 6), False, torch.float32),
    "causal-one-axis": (1, 11, 10, 2, 2, 16, 5, (True, False), torch.float32),
    "causal-both": (1, 9, 17, 1, 1, 16, (3, 7), True, torch.float32),
    "map-smaller-than-tile": (2, 5, 6, 1, 1, 16, (5, 3), False, torch.float32),
    "head-dim-128": (1, 9, 9, 1, 1, 128, 7, False, torch.bfloat16),
    "bf16": (2, 11, 13, 2, 2, 64, 9, False, torch.bfloat16),
    "fp16-causal": (1, 10, 9, 2, 1, 32, 3, True, torch.float16),
}


@interpreted
@pytest.mark.parametrize("case", CPU_CASES, ids=list(CPU_CASES))
def test_matches_float64(case):
    B, X, Y, H, kv_heads, D, kernel_size, causal, dtype = CPU_CASES[case]
    q, k, v = make_inputs(B, X, Y, H, D, dtype, kv_heads=kv_heads)
    errors = errors_against_float64(q, k, v, kernel_size, causal)
    assert max(errors.values()) < TOLERANCE[dtype], errors


@interpreted
def test_every_gpu_tile_stays_in_bounds_and_matches_float64(monkeypatch):
    """Each config the GPU autotunes over, forward (the persistent walk included: one program here, so
    it walks every tile) and backward, with every load and store checked against the launch's tensors."""
    from surge_ops.na2d import tma_kernels as tk

    q, k, v = make_inputs(2, 21, 13, 2, 16, torch.float32, kv_heads=1)
    for i, tile in enumerate(tk.TILES):  # each list cycled until the longest has run every tile
        dq_tile, dkdv_tile = tk.DQ_TILES[i % len(tk.DQ_TILES)], tk.DKDV_TILES[i % len(tk.DKDV_TILES)]
        monkeypatch.setattr(tk.na2d_fwd_tma, "configs", [tk.config(tile)])
        monkeypatch.setattr(tk.na2d_bwd_dq_tma, "configs", [tk.config(dq_tile, **tk.DQ_BOXES)])
        monkeypatch.setattr(tk.na2d_bwd_dkdv_tma, "configs", [tk.config(dkdv_tile, **tk.DKDV_BOXES)])
        for kernel_size, causal in ((9, False), (5, (False, True))):
            with bounds_checked():
                errors = errors_against_float64(q, k, v, kernel_size, causal)
            assert max(errors.values()) < TOLERANCE[torch.float32], (tile, kernel_size, errors)


@interpreted
def test_strided_views_in_and_out():
    """q, k, v as views of a packed qkv and the output written into a strided view, as the fused
    attention core calls it; scale=0 gives the window mean."""
    packed = torch.randn(1, 9, 11, 3, 2, 16)
    q, k, v = packed.unbind(3)
    out_storage = torch.empty(1, 9, 11, 2, 2, 16)
    grad_storage = torch.empty(1, 9, 11, 3, 2, 16)
    errors = errors_against_float64(q, k, v, 5, out=out_storage[:, :, :, 1], grads=grad_storage.unbind(3))
    assert max(errors.values()) < TOLERANCE[torch.float32], errors
    errors = errors_against_float64(q, k, v, 3, scale=0.0)
    assert max(errors.values()) < TOLERANCE[torch.float32], errors


def test_refusals_name_the_reason():
    q = torch.randn(1, 8, 8, 1, 16)
    assert "dilation" in na2d_triton.tma_refusal(q, q, q, q, neighborhood(3, 2, False, (8, 8)))
    odd = torch.randn(1, 8, 8, 1, 17)[..., :16]  # rows of 17 channels: strides not 16-byte multiples
    assert "query" in na2d_triton.tma_refusal(odd, q, q, q, neighborhood(3, 1, False, (8, 8)))
    with pytest.raises(ValueError, match="main_loop"):
        na2d_triton.forward(q, q, q, neighborhood(3, 1, False, (8, 8)), 1.0, main_loop="wgmma")
    with pytest.raises(ValueError, match="fused prologue"):
        na2d_triton.forward(q, q, q, neighborhood(3, 1, False, (8, 8)), 1.0, main_loop="tma",
                            norm_args=na2d_triton.no_norm_args(q))


@pytest.mark.cuda
@requires_hopper
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32], ids=["bf16", "fp16", "tf32"])
@pytest.mark.parametrize("side,heads", NAD_STAGES, ids=[f"{s}x{s}x{h}" for s, h in NAD_STAGES])
def test_nad_stage_shapes_cuda(side, heads, dtype):
    q, k, v = make_inputs(1, side, side, heads, 64, dtype, device="cuda", seed=side)
    with matmul_tf32(dtype == torch.float32):
        errors = errors_against_float64(q, k, v, 9)
    if dtype == torch.float32:  # TF32 accuracy, and not better: the tensor cores ran
        assert TF32_EXACT_BELOW < errors["out"] < TF32_TOLERANCE, errors
    else:
        assert max(errors.values()) < TOLERANCE[dtype], errors


@pytest.mark.cuda
@requires_hopper
@pytest.mark.parametrize("case", CPU_CASES, ids=list(CPU_CASES))
def test_odd_shapes_cuda(case):
    B, X, Y, H, kv_heads, D, kernel_size, causal, dtype = CPU_CASES[case]
    dtype = torch.bfloat16 if dtype == torch.float32 else dtype
    q, k, v = make_inputs(B, X, Y, H, D, dtype, device="cuda", kv_heads=kv_heads)
    errors = errors_against_float64(q, k, v, kernel_size, causal)
    assert max(errors.values()) < TOLERANCE[dtype], errors


@interpreted
def test_public_op_by_name_with_autograd():
    """surge_ops.na2d(..., backend="triton-tma") runs these kernels, gradients included."""
    import surge_ops

    q, k, v = (t.requires_grad_() for t in make_inputs(1, 10, 9, 2, 16, torch.float32, kv_heads=1))
    out = surge_ops.na2d(q, k, v, 5, backend="triton-tma")
    grad = torch.randn_like(out)
    out.backward(grad)
    nb = neighborhood(5, 1, False, q.shape[1:3])
    detached = [t.detach().double() for t in (q, k, v)]
    ref = na2d_reference(*detached, nb, 16**-0.5)[0]
    assert rel_err(out.detach(), ref) < TOLERANCE[torch.float32]
    for t, r in zip((q, k, v), na2d_reference_backward(grad.double(), *detached, nb, 16**-0.5)):
        assert rel_err(t.grad, r) < TOLERANCE[torch.float32]


@interpreted
def test_compiled_call_by_name_traces_into_one_graph():
    """Choosing the backend while torch.compile traces reads no data pointer (a fake tensor has none:
    every NAD block was a graph break on the TMA main loop, 21 in the 512 px decoder on the H200)."""
    q, k, v = make_inputs(1, 10, 9, 2, 16, torch.float32, kv_heads=1)

    def run(q, k, v):
        return surge_ops.na2d(q, k, v, 5, backend="triton-tma")

    torch._dynamo.reset()
    got = torch.compile(run, fullgraph=True, backend="aot_eager")(q, k, v)
    torch.testing.assert_close(got, run(q, k, v), rtol=0, atol=0)


def test_chosen_automatically_only_inside_device_time_only():
    from surge_ops.na2d.op import dispatcher
    from surge_ops.na2d.triton_tma import HOST_TIME

    q = torch.randn(1, 8, 8, 1, 16)
    nb = neighborhood(3, 1, False, (8, 8))
    assert dispatcher.select(None, q, q, q, nb, 1.0).name != "triton-tma"
    with surge_ops.device_time_only():  # the interpreter's refusal still counts on the CPU
        assert dispatcher.select(None, q, q, q, nb, 1.0).name != "triton-tma"
    assert dispatcher.explain(q, q, q, nb, 1.0)["triton-tma"] is not None
    if torch.cuda.is_available() and dispatcher.get("triton-tma").unavailable() is None:
        q = q.cuda()  # eager: its host time refuses it before any check of the call
        assert dispatcher.explain(q, q, q, nb, 1.0)["triton-tma"] == HOST_TIME


@pytest.mark.cuda
def test_device_time_only_takes_it_on_hopper_cuda():
    from surge_ops.na2d.op import dispatcher
    from surge_ops.qknorm_rope.op import dispatcher as fused

    if torch.cuda.get_device_capability()[0] < 9:
        pytest.skip("the TMA main loop needs a Hopper GPU")
    q = torch.randn(1, 64, 64, 2, 64, device="cuda", dtype=torch.bfloat16)
    nb = neighborhood(9, 1, False, (64, 64))
    qkv = torch.randn(1, 64, 64, 3 * 128, device="cuda", dtype=torch.bfloat16)
    params = [torch.ones(64, device="cuda"), torch.zeros(64, device="cuda")] * 2
    fused_args = (qkv, params, 2, nb, 1e-6, True, 0.125)
    assert dispatcher.select(None, q, q, q, nb, 0.125).name == "cuda"
    assert fused.select(None, *fused_args).name == "cuda"
    with surge_ops.device_time_only():
        assert dispatcher.select(None, q, q, q, nb, 0.125).name == "triton-tma"
        assert fused.select(None, *fused_args).name == "triton-tma"
        out = surge_ops.na2d(q, q, q, 9)
    ref = na2d_reference(*(t.double() for t in (q, q, q)), nb, 64**-0.5)[0]
    assert rel_err(out, ref) < TOLERANCE[torch.bfloat16]


def test_dilation_is_refused_by_name():
    from surge_ops.na2d.op import dispatcher

    q = torch.randn(1, 8, 8, 1, 16)
    assert "dilation" in dispatcher.get("triton-tma").unsupported(q, q, q, neighborhood(3, 2, False, (8, 8)), 1.0)


@pytest.mark.cuda
@requires_hopper
def test_public_op_by_name_cuda():
    import surge_ops

    q, k, v = make_inputs(1, 64, 48, 2, 64, torch.bfloat16, device="cuda")
    nb = neighborhood(9, 1, False, q.shape[1:3])
    out = surge_ops.na2d(q, k, v, 9, backend="triton-tma")
    ref = na2d_reference(q.double(), k.double(), v.double(), nb, 0.125)[0]
    assert rel_err(out, ref) < TOLERANCE[torch.bfloat16]
