"""Small versions of the ``bench_na2d.py`` rows, on whatever device is present (pytest-benchmark).

    pytest benchmarks/test_bench_na2d.py --benchmark-only

On a GPU: the NAD's 64^2 x 8 heads stage (D 64, k 9) in bf16 and fp32 for every backend that can
run. On a CPU: a 12 x 12 map (Triton in its interpreter: tooling, not speed). Each benchmark also
checks its result against the torch reference, so a number never comes from a wrong kernel.
"""

from __future__ import annotations

import pytest
import torch

import surge_ops
from benchmarks import bench_na2d as bench
from benchmarks import harness
from tests.surge_ops.kernel_checks import rel_err

GPU = torch.cuda.is_available()
DEVICE = torch.device("cuda" if GPU else "cpu")
SIDE, HEADS, HEAD_DIM, KERNEL = (64, 8, 64, 9) if GPU else (12, 2, 16, 5)
DTYPES = ["bf16", "fp32"] if GPU else ["fp32"]
TOLERANCE = {"bf16": 2e-2, "fp32": 1e-4}


def inputs(dtype_name: str, count: int = 3):
    gen = torch.Generator(DEVICE).manual_seed(torch.seed() % 2**62)
    return [torch.randn(1, SIDE, SIDE, HEADS, HEAD_DIM, generator=gen, device=DEVICE, dtype=bench.DTYPES[dtype_name])
            for _ in range(count)]


def implementation(name: str):
    if not GPU and name == "flex":
        pytest.skip("flex attention under torch.compile is timed on GPUs only")
    fn, reason = bench.na2d_impl(name, KERNEL, SIDE, DEVICE)
    if fn is None:
        pytest.skip(f"{name}: {reason}")
    if isinstance(fn, bench.KernelsOnly):
        return lambda q, k, v: fn.forward(q, k, v)[0]
    return fn


def timed(benchmark, fn):
    def call():
        out = fn()
        harness.synchronize(DEVICE)
        return out

    return benchmark.pedantic(call, rounds=5, warmup_rounds=1, iterations=1)


ATTENTION_IMPLS = [i for i in bench.NA2D_IMPLS if i != "autograd-only"]


@pytest.mark.parametrize("dtype_name", DTYPES)
@pytest.mark.parametrize("impl", ATTENTION_IMPLS)
def test_na2d_forward(benchmark, impl, dtype_name):
    attend = implementation(impl)
    q, k, v = inputs(dtype_name)
    with torch.no_grad():
        out = timed(benchmark, lambda: attend(q, k, v))
        ref = surge_ops.na2d(q.double(), k.double(), v.double(), KERNEL, backend="torch")
    assert rel_err(out, ref) < TOLERANCE[dtype_name]


# fp32's forward + backward through the interpreter is the quick suite's slowest benchmark (12 s): slow
@pytest.mark.parametrize("dtype_name", [pytest.param(d, marks=pytest.mark.slow) if d == "fp32" else d for d in DTYPES])
@pytest.mark.parametrize("impl", [i for i in ATTENTION_IMPLS if not i.endswith("-kernels")])
def test_na2d_forward_backward(benchmark, impl, dtype_name):
    attend = implementation(impl)
    if impl == "natten" and not GPU:
        pytest.skip("natten has no backward pass on the CPU")
    q, k, v = inputs(dtype_name)
    timed(benchmark, bench.forward_and_backward(attend, (q, k, v)))
    leaves = [t.detach().requires_grad_() for t in (q, k, v)]
    ref_leaves = [t.detach().double().requires_grad_() for t in (q, k, v)]
    grad = torch.randn_like(q)
    grads = torch.autograd.grad(attend(*leaves), leaves, grad)
    ref_grads = torch.autograd.grad(surge_ops.na2d(*ref_leaves, KERNEL, backend="torch"), ref_leaves, grad.double())
    for name, got, ref in zip("qkv", grads, ref_grads):
        assert rel_err(got, ref) < TOLERANCE[dtype_name], f"d{name}"


@pytest.mark.slow
@pytest.mark.parametrize("dtype_name", DTYPES)
@pytest.mark.parametrize("impl", bench.FUSED_IMPLS)
def test_fused_core_forward_backward(benchmark, impl, dtype_name):
    if impl == "unfused-natten" and not GPU:
        pytest.skip("natten has no backward pass on the CPU")
    fn, reason = bench.fused_impl(impl, HEADS, KERNEL)
    if fn is None:
        pytest.skip(f"{impl}: {reason}")
    dtype = bench.DTYPES[dtype_name]
    qkv = torch.randn(1, SIDE, SIDE, 3 * HEADS * HEAD_DIM, device=DEVICE, dtype=dtype)
    params = [torch.randn(HEAD_DIM, device=DEVICE, dtype=dtype) * 0.2 + offset for offset in (1, 0, 1, 0)]
    if isinstance(fn, bench.FusedKernelsOnly):
        dqkv = timed(benchmark, fn.forward_and_backward(qkv, *params))[0]
        leaves = [t.detach().double().requires_grad_() for t in (qkv, *params)]
        ref = surge_ops.na2d_qknorm_rope(*leaves, heads=HEADS, kernel_size=KERNEL, backend="torch")
        (ref_dqkv,) = torch.autograd.grad(ref, leaves[:1], fn.grad.double())
        assert rel_err(dqkv, ref_dqkv) < TOLERANCE[dtype_name]
        return
    timed(benchmark, bench.forward_and_backward(fn, (qkv, *params)))
    with torch.no_grad():
        out = fn(qkv, *params)
        ref = surge_ops.na2d_qknorm_rope(qkv.double(), *(p.double() for p in params), heads=HEADS,
                                         kernel_size=KERNEL, backend="torch")
    assert rel_err(out, ref) < TOLERANCE[dtype_name]


@pytest.mark.slow
def test_script_runs_end_to_end_on_the_cpu(tmp_path):
    """``main`` writes its JSON and markdown (rows, ceilings, completion flag), here on the CPU with
    the torch reference at the smallest NAD stage."""
    import json

    bench.main(["--device", "cpu", "--stages", "32", "--impls", "reference", "autograd-only", "--dtypes", "fp32",
                "--no-fused", "--passes", "fwd", "fwd+bwd", "--iters", "1", "--head-dim", "16", "--out", str(tmp_path)])
    (result,) = tmp_path.glob("bench_na2d_*.json")
    data = json.loads(result.read_text())
    assert data["interrupted"] is False and data["host_profiles"] == []
    rows = {(r["impl"], r["pass"]): r for r in data["rows"]}
    assert set(rows) == {(i, p) for i in ("reference", "autograd-only") for p in ("fwd", "fwd+bwd")}
    assert all(r["ms"] > 0 and r["floor_ms"] > 0 for r in rows.values())
    assert result.with_suffix(".md").exists()


@pytest.mark.slow
def test_kernel_profiles_land_in_the_json_and_the_markdown(tmp_path):
    import json

    bench.main(["--device", "cpu", "--stages", "32", "--impls", "reference", "--dtypes", "fp32", "--no-fused",
                "--passes", "fwd", "--iters", "1", "--head-dim", "16", "--out", str(tmp_path), "--profile-kernels"])
    (result,) = tmp_path.glob("bench_na2d_*.json")
    (profile,) = json.loads(result.read_text())["kernel_profiles"]
    assert (profile["impl"], profile["pass"]) == ("reference", "fwd") and profile["kernels"]
    markdown = result.with_suffix(".md").read_text()
    assert "## Top kernels of each row" in markdown and profile["kernels"][0]["kernel"].split("(")[0] in markdown


@pytest.mark.slow
def test_fused_rows_time_each_requested_pass(tmp_path):
    """``--fused-passes fwd fwd+bwd`` gives the fused-core comparison a forward row beside its
    forward + backward row, each with its own floor (the forward moves fewer bytes)."""
    import json

    bench.main(["--device", "cpu", "--stages", "32", "--impls", "unfused-natten", "--dtypes", "fp32",
                "--fused-passes", "fwd", "fwd+bwd", "--passes", "fwd", "--iters", "1", "--head-dim", "16",
                "--out", str(tmp_path)])
    (result,) = tmp_path.glob("bench_na2d_*.json")
    rows = {r["pass"]: r for r in json.loads(result.read_text())["rows"] if r["op"] == "qknorm_rope+na2d"}
    if any(r["ms"] is None for r in rows.values()):
        pytest.skip(f"natten unavailable: {rows['fwd'].get('note')}")
    assert set(rows) == {"fwd", "fwd+bwd"}
    assert 0 < rows["fwd"]["floor_ms"] < rows["fwd+bwd"]["floor_ms"]
    assert all(r["ms"] > 0 for r in rows.values())


@pytest.mark.parametrize("side,kernel_size,block", [(12, 5, 16), (20, 7, 16), (32, 9, 128)])
def test_flex_block_mask_from_the_geometry_holds_every_neighbour(side, kernel_size, block):
    """The analytic BlockMask lists every block that create_block_mask's N x N evaluation finds, and
    flex attention with it is neighbourhood attention."""
    from torch.nn.attention.flex_attention import create_block_mask, flex_attention

    ours = bench.neighbourhood_block_mask(kernel_size, side, "cpu", block=block)
    dense = create_block_mask(bench.neighbourhood_mask_mod(kernel_size, side), None, None, side * side, side * side,
                              device="cpu", BLOCK_SIZE=block)
    assert bool(((dense.to_dense() > 0) <= (ours.to_dense() > 0)).all())
    q, k, v = (torch.randn(1, 2, side * side, 16, dtype=torch.float64) for _ in range(3))
    out = flex_attention(q, k, v, block_mask=ours)
    to_map = lambda t: t.transpose(1, 2).reshape(1, side, side, 2, 16)  # noqa: E731
    ref = surge_ops.na2d(to_map(q), to_map(k), to_map(v), kernel_size, backend="torch")
    torch.testing.assert_close(to_map(out), ref)


def test_flex_rows_may_compile_once_per_stage_and_dtype(monkeypatch):
    """Ten (stage, dtype) flex rows in one process recompile flex_attention ten times; dynamo's default
    limit (8) would turn the last rows into unfused, out-of-memory ones."""
    import torch._dynamo

    monkeypatch.setattr(torch._dynamo.config, "recompile_limit", 8)
    harness.allow_many_compiles()
    assert torch._dynamo.config.recompile_limit >= 2 * len(bench.NAD_STAGES) * len(bench.DTYPES)


@pytest.mark.cuda
@pytest.mark.skipif(not (torch.cuda.is_available() and torch.cuda.get_device_capability()[0] >= 9),
                    reason="needs a Hopper GPU")
def test_tma_rows_run_on_hopper():
    """The TMA rows' refusal probe is a 16-bit tensor: on a Hopper GPU nothing refuses them (an fp32
    probe once refused them as exact fp32 in a bf16 run)."""
    assert bench.main_loop_refusal("tma", 9, 64, torch.device("cuda")) is None
