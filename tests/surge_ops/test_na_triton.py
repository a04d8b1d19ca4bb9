"""The general Triton kernels (surge_ops/na/triton*.py: rank 1-3, stride, dilation, causal axes,
additional keys/values) against the float64 reference, forward and backward.

The reference is the spec (tests/surge_ops/test_na.py ties it to NATTEN and to a dense-mask oracle).
On the CPU the kernels run in Triton's interpreter; every tile a GPU autotunes over runs
bounds-checked; buffers the backend allocates are NaN-poisoned. The ``cuda`` tests repeat the
comparison at realistic shapes.
"""

from __future__ import annotations

import random

import pytest
import torch

import surge_ops
from surge_ops._checks import Window
from surge_ops.na import triton as general
from surge_ops.na.reference import na_reference, na_reference_backward
from tests.seeding import fresh_seed
from .kernel_checks import TOLERANCE, matmul_tf32, poisoned_allocations, rel_err
from .triton_bounds import bounds_checked, interpreter_builder

pytestmark = pytest.mark.skipif(general.triton_unavailable() is not None, reason=str(general.triton_unavailable()))
interpreted = pytest.mark.skipif(interpreter_builder() is None, reason="runs the kernels in Triton's interpreter")
requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
GRADS = ("dq", "dk", "dv", "d_additional_keys", "d_additional_values")


@pytest.fixture(autouse=True)
def poisoned_buffers():
    with poisoned_allocations():
        yield


def random_case(rng: random.Random, rank: int, max_side: int = 11):
    """A random call: sizes no tile divides, kernel <= side // dilation, stride 1..kernel, dilation,
    causal per axis, even and odd kernels, 0-16 additional tokens, GQA, head dims 16 or 32."""
    spatial, kernel, stride, dilation, causal = [], [], [], [], []
    for _ in range(rank):
        d = rng.choice([1, 1, 2])
        k = rng.randint(2, 5)
        side = rng.randint(max(k * d, 3), max(k * d, max_side))
        spatial.append(side)
        kernel.append(k)
        stride.append(rng.randint(1, k))
        dilation.append(d)
        causal.append(rng.random() < 0.3)
    kv_heads = rng.choice([1, 2])
    heads = kv_heads * rng.choice([1, 2])
    return (tuple(spatial), Window(tuple(kernel), tuple(stride), tuple(dilation), tuple(causal)), heads, kv_heads,
            rng.choice([16, 32]), rng.choice([0, 0, 1, 5, 16]), rng.choice([1, 2]))


def make_inputs(spatial, heads, kv_heads, head_dim, extra, batch, dtype=torch.float32, device="cpu", seed=0):
    gen = torch.Generator(device).manual_seed(fresh_seed(seed))
    randn = lambda *shape: torch.randn(*shape, generator=gen, device=device, dtype=dtype)  # noqa: E731
    q = randn(batch, *spatial, heads, head_dim)
    k, v = randn(batch, *spatial, kv_heads, head_dim), randn(batch, *spatial, kv_heads, head_dim)
    ek = randn(batch, extra, kv_heads, head_dim) if extra else None
    ev = randn(batch, extra, kv_heads, head_dim) if extra else None
    return q, k, v, ek, ev


def errors(q, k, v, ek, ev, window, scale=None):
    """rel_err of out, lse and every gradient against the float64 reference."""
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    out, lse = general.forward(q, k, v, window, scale, ek, ev)
    grad_out = torch.randn_like(out)
    grads = general.backward(grad_out, q, k, v, out, lse, window, scale, ek, ev)
    as64 = [None if t is None else t.double() for t in (q, k, v, ek, ev)]
    ref_out, ref_lse = na_reference(*as64[:3], window, scale, *as64[3:])
    ref_grads = na_reference_backward(grad_out.double(), *as64[:3], window, scale, *as64[3:])
    assert out.dtype == q.dtype and out.shape == q.shape and lse.shape == q.shape[:-1]
    found = {"out": rel_err(out, ref_out), "lse": rel_err(lse, ref_lse)}
    for name, g, r in zip(GRADS, grads, ref_grads):
        if r is not None:
            found[name] = rel_err(g, r)
    return found


# two draws a rank in the quick suite, more in the slow one (the interpreter takes seconds a call)
DRAWS = [0, 1, *(pytest.param(d, marks=pytest.mark.slow) for d in range(2, 8))]


@interpreted
@pytest.mark.parametrize("rank", [1, 2, 3])
@pytest.mark.parametrize("draw", DRAWS)
def test_random_calls_match_float64(rank, draw):
    rng = random.Random(fresh_seed(100 * rank + draw))
    spatial, window, heads, kv_heads, head_dim, extra, batch = random_case(rng, rank, max_side={1: 20, 2: 11, 3: 6}[rank])
    q, k, v, ek, ev = make_inputs(spatial, heads, kv_heads, head_dim, extra, batch, seed=draw)
    found = errors(q, k, v, ek, ev, window)
    assert max(found.values()) < TOLERANCE[torch.float32], (spatial, window, heads, kv_heads, extra, found)


CASES = {
    # name: (spatial, window, heads, kv_heads, head_dim, extra, batch)
    "1d-blocked-stride-eq-kernel": ((23,), Window((5,), (5,), (1,), (False,)), 2, 1, 16, 0, 2),
    "1d-causal-stride-dilation": ((26,), Window((4,), (3,), (2,), (True,)), 1, 1, 32, 4, 1),
    "2d-stride-2-additional-16": ((13, 11), Window((5, 3), (2, 2), (1, 1), (False, False)), 2, 2, 16, 16, 1),
    "2d-causal-axis-even-kernel": ((10, 12), Window((4, 6), (1, 3), (2, 1), (True, False)), 4, 2, 16, 1, 1),
    "2d-plain-through-general": ((9, 10), Window((3, 3), (1, 1), (1, 1), (False, False)), 1, 1, 64, 0, 1),
    "3d-volume": ((6, 7, 5), Window((3, 2, 3), (2, 1, 3), (1, 2, 1), (False, True, False)), 2, 1, 16, 3, 1),
}


@interpreted
@pytest.mark.parametrize("case", CASES, ids=list(CASES))
def test_cases_match_float64(case):
    spatial, window, heads, kv_heads, head_dim, extra, batch = CASES[case]
    q, k, v, ek, ev = make_inputs(spatial, heads, kv_heads, head_dim, extra, batch)
    found = errors(q, k, v, ek, ev, window)
    assert max(found.values()) < TOLERANCE[torch.float32], found


@interpreted
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=["bf16", "fp16"])
def test_16_bit_inputs(dtype):
    spatial, window, heads, kv_heads, head_dim, extra, batch = CASES["2d-stride-2-additional-16"]
    q, k, v, ek, ev = make_inputs(spatial, heads, kv_heads, head_dim, extra, batch, dtype=dtype)
    found = errors(q, k, v, ek, ev, window)
    assert max(found.values()) < TOLERANCE[dtype], found


@interpreted
def test_scale_zero_is_honoured():
    q, k, v, ek, ev = make_inputs((9,), 1, 1, 16, 3, 1)
    found = errors(q, k, v, ek, ev, Window((3,), (2,), (1,), (False,)), scale=0.0)
    assert max(found.values()) < TOLERANCE[torch.float32], found


@interpreted
@pytest.mark.parametrize("rank", [1, 2, pytest.param(3, marks=pytest.mark.slow)])
def test_every_gpu_tile_stays_in_bounds_and_matches_float64(rank, monkeypatch):
    """Forward, dq and dk/dv with each tile a GPU may autotune to for this rank, and the additional
    keys' kernel, with every load and store checked against the launch's tensors."""
    from surge_ops.na import triton_kernels as tk

    spatial = {1: (21,), 2: (11, 9), 3: (5, 7, 6)}[rank]
    window = Window((3,) * rank, (2,) + (1,) * (rank - 1), (1,) * (rank - 1) + (2,), (False,) * (rank - 1) + (True,))
    q, k, v, ek, ev = make_inputs(spatial, 2, 1, 16, 5, 2)
    for tile in tk.TILES[rank]:
        for kernels in (tk.FORWARD, tk.BACKWARD_DQ, tk.BACKWARD_DKDV):
            monkeypatch.setattr(kernels[rank], "configs", [tk._config(tile)])
        with bounds_checked():
            found = errors(q, k, v, ek, ev, window)
        assert max(found.values()) < TOLERANCE[torch.float32], (tile, found)


def test_tables_hold_the_reference_windows():
    """Each axis table: the window start of every query, and for every key the first and last query
    whose window holds it, against a brute-force count over the reference's windows."""
    from surge_ops.na.reference import axis_window

    rng = random.Random(fresh_seed(7))
    for _ in range(40):
        kernel, dilation = rng.randint(2, 6), rng.randint(1, 3)
        length, stride, causal = rng.randint(kernel * dilation, 30), rng.randint(1, kernel), rng.random() < 0.4
        start, first, last = general.axis_tables(length, kernel, stride, dilation, causal)
        index, valid = axis_window(length, kernel, dilation, causal, stride=stride)
        for j in range(length):
            seers = [i // dilation for i in range(length) if (index[i][valid[i]] == j).any()]
            if seers:
                assert (first[j].item(), last[j].item()) == (min(seers), max(seers)), (length, kernel, stride, j)
        for i in range(length):
            assert index[i][valid[i]].min().item() == i % dilation + dilation * max(start[i].item(), 0)


@interpreted
def test_public_ops_run_it_by_name_with_autograd():
    """na1d / na2d / na3d(..., backend="triton") on calls beyond the plain case: these kernels, with
    gradients for every input, additional tokens included."""
    for fn, spatial in ((surge_ops.na1d, (12,)), (surge_ops.na2d, (9, 8)), (surge_ops.na3d, (5, 4, 6))):
        rank = len(spatial)
        q, k, v, ek, ev = (t.requires_grad_() for t in make_inputs(spatial, 2, 1, 16, 3, 1))
        out = fn(q, k, v, 3, stride=2, additional_keys=ek, additional_values=ev, backend="triton")
        grad = torch.randn_like(out)
        out.backward(grad)
        window = Window((3,) * rank, (2,) * rank, (1,) * rank, (False,) * rank)
        detached = [t.detach().double() for t in (q, k, v, ek, ev)]
        ref_out, _ = na_reference(*detached[:3], window, 16**-0.5, *detached[3:])
        assert rel_err(out.detach(), ref_out) < TOLERANCE[torch.float32]
        ref_grads = na_reference_backward(grad.double(), *detached[:3], window, 16**-0.5, *detached[3:])
        for t, r in zip((q, k, v, ek, ev), ref_grads):
            assert rel_err(t.grad, r) < TOLERANCE[torch.float32], fn.__name__


# realistic shapes (issue: a 64 x 64 x 32 volume, a 4096-token sequence, the NAD stages with stride 2)
GPU_CASES = {
    "na3d-64x64x32": ((64, 64, 32), Window((3, 3, 3), (1, 1, 1), (1, 1, 1), (False, False, False)), 2, 2, 32, 0),
    "na1d-4096": ((4096,), Window((33,), (1,), (1,), (True,)), 4, 2, 64, 8),
    "na2d-128-stride-2": ((128, 128), Window((9, 9), (2, 2), (1, 1), (False, False)), 4, 4, 64, 0),
    "na2d-512-stride-2": ((512, 512), Window((9, 9), (2, 2), (1, 1), (False, False)), 1, 1, 64, 16),
}


@pytest.mark.cuda
@requires_cuda
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32], ids=["bf16", "fp32"])
@pytest.mark.parametrize("case", GPU_CASES, ids=list(GPU_CASES))
def test_realistic_shapes_cuda(case, dtype):
    spatial, window, heads, kv_heads, head_dim, extra = GPU_CASES[case]
    q, k, v, ek, ev = make_inputs(spatial, heads, kv_heads, head_dim, extra, 1, dtype=dtype, device="cuda")
    with matmul_tf32(False):
        found = errors(q, k, v, ek, ev, window)
    assert max(found.values()) < TOLERANCE[dtype], found
