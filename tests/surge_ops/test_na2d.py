"""na2d: the torch reference against natten and a float64 dense-mask oracle; the op's plumbing."""

from __future__ import annotations

import pathlib
import random
import re
import subprocess
import sys
import textwrap
import warnings

import pytest
import torch

import surge_ops
from surge_ops import na2d
from surge_ops._checks import neighborhood
from surge_ops.na2d.reference import na2d_reference

from ..slow import quick_first
from .kernel_checks import matmul_tf32
from .na2d_oracle import dense_na2d

natten = pytest.importorskip("natten")


def random_case(rng: random.Random) -> dict:
    """One random problem: batch, heads, head dim, per-axis kernel/dilation/causal and a map that fits."""
    kernel = tuple(rng.choice([3, 5, 7, 9, 11, 13] * 3 + [2, 4, 6, 8, 10, 12]) for _ in range(2))
    dilation = tuple(rng.choice([1, 1, 2, 3]) for _ in range(2))
    causal = tuple(rng.random() < 0.2 for _ in range(2))
    spatial = tuple(rng.randint(k * d, max(40, k * d)) for k, d in zip(kernel, dilation))
    heads = rng.randint(1, 4)
    kv_heads = rng.choice([h for h in range(1, heads + 1) if heads % h == 0])
    return dict(batch=rng.randint(1, 4), heads=heads, kv_heads=kv_heads, dim=rng.choice([8, 16, 32, 64]),
                spatial=spatial, kernel=kernel, dilation=dilation, causal=causal)


def make_qkv(case, dtype=torch.float32):
    B, (X, Y), D = case["batch"], case["spatial"], case["dim"]
    q = torch.randn(B, X, Y, case["heads"], D, dtype=dtype)
    k = torch.randn(B, X, Y, case["kv_heads"], D, dtype=dtype)
    v = torch.randn(B, X, Y, case["kv_heads"], D, dtype=dtype)
    return q, k, v


def call_natten(q, k, v, case):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return natten.na2d(q, k, v, case["kernel"], dilation=case["dilation"], is_causal=case["causal"])


SWEEP = [random_case(random.Random(i)) for i in range(220)]


@pytest.mark.parametrize("case", quick_first(SWEEP, 5), ids=lambda c: "b{batch}h{heads}/{kv_heads}d{dim}s{spatial}k{kernel}d{dilation}c{causal}".format(**c).replace(" ", ""))
def test_reference_matches_natten_fp32(case):
    q, k, v = make_qkv(case)
    out = na2d(q, k, v, case["kernel"], dilation=case["dilation"], is_causal=case["causal"], backend="torch")
    torch.testing.assert_close(out, call_natten(q, k, v, case), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("case", quick_first(SWEEP[:24], 4), ids=lambda c: f"k{c['kernel']}d{c['dilation']}c{c['causal']}".replace(" ", ""))
def test_reference_matches_natten_bf16(case):
    # bf16 inputs, fp32 accumulation in both; the outputs are rounded to bf16 (8 mantissa bits), so
    # elements agree to about 2^-8 relative, and natten's flex path may round its intermediate
    # probabilities to bf16 too: tolerance 2e-2 relative to the output scale.
    q, k, v = make_qkv(case, torch.bfloat16)
    out = na2d(q, k, v, case["kernel"], dilation=case["dilation"], is_causal=case["causal"], backend="torch")
    expected = call_natten(q, k, v, case)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), expected.float(), rtol=2e-2, atol=2e-2)


@pytest.mark.parametrize("case", SWEEP[:40:4], ids=lambda c: f"k{c['kernel']}d{c['dilation']}c{c['causal']}".replace(" ", ""))
def test_reference_forward_matches_dense_oracle(case):
    small = dict(case, spatial=tuple(min(s, max(k * d, 14)) for s, k, d in zip(case["spatial"], case["kernel"], case["dilation"])))
    q, k, v = make_qkv(small, torch.float64)
    out = na2d(q, k, v, small["kernel"], dilation=small["dilation"], is_causal=small["causal"], backend="torch")
    expected = dense_na2d(q, k, v, small["kernel"], small["dilation"], small["causal"])
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "spatial,kernel,dilation,causal,heads",
    quick_first([((5, 6), (3, 3), (1, 1), (False, False), (2, 1)),
                 ((6, 5), (2, 4), (2, 1), (True, False), (2, 2)),
                 ((7, 4), (3, 2), (2, 2), (False, True), (1, 1))], 1, several_names=True),
)
def test_reference_gradcheck(spatial, kernel, dilation, causal, heads):
    X, Y = spatial
    q = torch.randn(1, X, Y, heads[0], 4, dtype=torch.float64, requires_grad=True)
    k = torch.randn(1, X, Y, heads[1], 4, dtype=torch.float64, requires_grad=True)
    v = torch.randn(1, X, Y, heads[1], 4, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda *t: na2d(*t, kernel, dilation=dilation, is_causal=causal, backend="torch"), (q, k, v))


@pytest.mark.parametrize("case", SWEEP[40:100:6], ids=lambda c: f"k{c['kernel']}d{c['dilation']}c{c['causal']}".replace(" ", ""))
def test_reference_backward_matches_dense_oracle(case):
    # The op's analytic backward against autograd through the float64 dense oracle.
    small = dict(case, spatial=tuple(min(s, max(k * d, 16)) for s, k, d in zip(case["spatial"], case["kernel"], case["dilation"])))
    q, k, v = (t.requires_grad_() for t in make_qkv(small, torch.float64))
    out = na2d(q, k, v, small["kernel"], dilation=small["dilation"], is_causal=small["causal"], backend="torch")
    expected = dense_na2d(q, k, v, small["kernel"], small["dilation"], small["causal"])
    cotangent = torch.randn_like(out)
    grads = torch.autograd.grad(out, (q, k, v), cotangent)
    expected_grads = torch.autograd.grad(expected, (q, k, v), cotangent)
    for got, want in zip(grads, expected_grads):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)


def test_fp32_backward_matches_float64():
    case = dict(batch=2, heads=4, kv_heads=2, dim=16, spatial=(19, 23), kernel=(7, 5), dilation=(2, 1), causal=(False, False))
    q, k, v = (t.requires_grad_() for t in make_qkv(case))
    out = na2d(q, k, v, case["kernel"], dilation=case["dilation"], backend="torch")
    cotangent = torch.randn_like(out)
    grads = torch.autograd.grad(out, (q, k, v), cotangent)
    q64, k64, v64 = (t.detach().double().requires_grad_() for t in (q, k, v))
    expected = dense_na2d(q64, k64, v64, case["kernel"], case["dilation"])
    expected_grads = torch.autograd.grad(expected, (q64, k64, v64), cotangent.double())
    for got, want in zip(grads, expected_grads):
        assert (got.double() - want).norm() / want.norm() < 1e-5


def test_plain_reference_is_differentiable_by_autograd():
    q, k, v = (torch.randn(2, 9, 11, 2, 8, dtype=torch.float64, requires_grad=True) for _ in range(3))
    nb = neighborhood(5, 1, False, (9, 11))
    out, lse = na2d_reference(q, k, v, nb, 8**-0.5)
    assert lse.shape == (2, 9, 11, 2)
    cotangent = torch.randn_like(out)
    grads = torch.autograd.grad(out, (q, k, v), cotangent)
    expected = torch.autograd.grad(dense_na2d(q, k, v, (5, 5)), (q, k, v), cotangent)
    for got, want in zip(grads, expected):
        torch.testing.assert_close(got, want)


def test_scale_is_honoured_including_zero():
    q, k, v = (torch.randn(1, 10, 10, 1, 8) for _ in range(3))
    out = na2d(q, k, v, 3, scale=0.0, backend="torch")
    # scale 0: uniform weights over each window, i.e. a 3x3 box mean of v (windows shifted inward).
    torch.testing.assert_close(out, dense_na2d(q, k, v, (3, 3), scale=0.0).float(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(na2d(q, k, v, 3, scale=0.3, backend="torch"),
                               dense_na2d(q, k, v, (3, 3), scale=0.3).float(), rtol=1e-5, atol=1e-6)


def test_opcheck_forward_and_backward():
    q, k, v = (torch.randn(2, 8, 9, 2, 8, requires_grad=True) for _ in range(3))
    args = (q, k, v, [3, 5], [2, 1], [False, True], 0.3, "torch")
    torch.library.opcheck(torch.ops.surge_ops.na2d_forward.default, args)
    out, lse = torch.ops.surge_ops.na2d_forward(*[a.detach() if torch.is_tensor(a) else a for a in args])
    bargs = (torch.randn_like(out), q.detach(), k.detach(), v.detach(), out, lse, [3, 5], [2, 1], [False, True], 0.3, "torch")
    torch.library.opcheck(torch.ops.surge_ops.na2d_backward.default, bargs)


class TinyNABlock(torch.nn.Module):
    def __init__(self, dim=16, heads=2):
        super().__init__()
        self.heads = heads
        self.qkv = torch.nn.Linear(dim, 3 * dim)
        self.proj = torch.nn.Linear(dim, dim)

    def forward(self, x):
        B, X, Y, C = x.shape
        q, k, v = self.qkv(x).view(B, X, Y, 3, self.heads, C // self.heads).unbind(3)
        return x + self.proj(na2d(q, k, v, 5, backend="torch").reshape(B, X, Y, C))


@pytest.mark.slow
def test_torch_compile_fullgraph_matches_eager():
    block = TinyNABlock()
    x = torch.randn(2, 12, 13, 16, requires_grad=True)
    compiled = torch.compile(block, fullgraph=True)
    out, expected = compiled(x), block(x)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)
    cotangent = torch.randn_like(out)
    torch.testing.assert_close(torch.autograd.grad(out, x, cotangent)[0], torch.autograd.grad(expected, x, cotangent)[0],
                               rtol=1e-5, atol=1e-5)


MEMORY_PROBE = textwrap.dedent("""
    import resource, torch, surge_ops
    torch.manual_seed(0)
    q, k, v = (torch.randn(1, 512, 512, 1, 64) for _ in range(3))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = surge_ops.na2d(q, k, v, 9, backend="torch")
    assert torch.isfinite(out).all()
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print((after - before) * 1024)
""")


@pytest.mark.slow
def test_512x512_reference_stays_under_2_gib():
    done = subprocess.run([sys.executable, "-c", MEMORY_PROBE], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    extra = int(done.stdout.strip().splitlines()[-1])
    assert extra < 2 * 2**30, f"reference used {extra / 2**30:.2f} GiB extra at 512 x 512"


# ---- dispatch ----------------------------------------------------------------------------------

def test_backends_report_reasons():
    report = surge_ops.backends()
    assert report["na2d"]["torch"] is None
    assert set(report["na2d"]) >= {"torch", "natten"}
    for op, backends in report.items():
        for name, reason in backends.items():
            assert reason is None or isinstance(reason, str) and reason


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_cuda_backend_unavailable_says_why_and_how():
    if "cuda" not in surge_ops.backends()["na2d"]:
        pytest.skip("na2d has no cuda backend module in this checkout")
    from surge_ops._extension import _load_error

    # A built extension on a machine without a GPU names the missing device; a missing build says how to make one.
    expected = "no CUDA device" if _load_error() is None else "pip install --no-build-isolation"
    q = torch.randn(1, 9, 9, 1, 8)
    with pytest.raises(surge_ops.BackendUnavailableError, match=expected):
        na2d(q, q, q, 3, backend="cuda")


@pytest.mark.parametrize("allowed", [False, True])
def test_cuda_backend_passes_the_tf32_flag_to_the_kernels(allowed, monkeypatch):
    """fp32 runs TF32 tensor cores or exact FMA kernels by torch's flag, read at call time."""
    from surge_ops.na2d import cuda as na2d_cuda

    seen = {}

    class RecordingOps:
        def na2d_fwd(self, *args):
            seen["allow_tf32"] = args[-1]
            return args[0], None

    monkeypatch.setattr(na2d_cuda, "cuda_ops", RecordingOps)
    q = torch.zeros(1, 8, 8, 1, 16)
    with matmul_tf32(allowed):
        na2d_cuda.BACKEND.forward(q, q, q, neighborhood(3, 1, False, (8, 8)), 1.0)
    assert seen["allow_tf32"] is allowed


OPS_SOURCE = pathlib.Path(__file__).resolve().parents[2] / "csrc" / "na2d" / "ops.cu"
SCHEMA_TYPES = {"Tensor": torch.Tensor, "List[int]": list, "float": float, "bool": bool}


def extension_schemas() -> dict:
    """The na2d ops of ``torch.ops.surge_ops_C`` as ``csrc/na2d/ops.cu`` declares them (its ``m.def``
    string literals), parsed by torch's schema parser: name -> FunctionSchema."""
    schemas = {}
    for literals in re.findall(r'm\.def\(((?:\s*"[^"]*")+)\s*\)', OPS_SOURCE.read_text()):
        schema = torch._C.parse_schema("".join(re.findall(r'"([^"]*)"', literals)))
        schemas[schema.name] = schema
    return schemas


class SchemaOps:
    """A stand-in for ``torch.ops.surge_ops_C``: each call is bound to ops.cu's schema of that op by
    position (the count and each argument's type checked) and recorded as {argument name: value};
    the outputs are zeros of the shapes the kernels return."""

    def __init__(self):
        self.schemas, self.calls = extension_schemas(), []

    def __getattr__(self, name):
        schema = self.schemas[name]

        def op(*args):
            assert len(args) == len(schema.arguments), (name, len(args), str(schema))
            bound = {}
            for argument, value in zip(schema.arguments, args):
                kind = SCHEMA_TYPES[str(argument.type)]
                assert isinstance(value, torch.Tensor) if kind is torch.Tensor else type(value) is kind, \
                    (name, argument.name, value)
                assert kind is not list or all(type(item) is int for item in value), (name, argument.name, value)
                bound[argument.name] = value
            self.calls.append((name, bound))
            q = bound["query"]
            if name == "na2d_fwd":
                return torch.zeros_like(q), q.new_zeros(q.shape[:-1])
            return tuple(torch.zeros_like(bound[tensor]) for tensor in ("query", "key", "value"))

        return op


def test_ops_cu_declares_the_na2d_ops_with_a_stride():
    schemas = extension_schemas()
    for name in ("na2d_fwd", "na2d_bwd"):
        names = [a.name for a in schemas[name].arguments]
        assert names[-5:] == ["kernel_size", "stride", "dilation", "scale", "allow_tf32"], (name, names)


@pytest.mark.parametrize("form", ["plain", "stride"])
def test_cuda_backend_calls_the_extension_as_ops_cu_declares(form, monkeypatch):
    """Both forms of the cuda backend pass every argument where ops.cu's schemas put it: per-axis
    values that differ in every slot, so a swap shows (the plain form's stride is [1, 1])."""
    from surge_ops._checks import Neighborhood, Window
    from surge_ops.na2d import cuda as na2d_cuda

    ops = SchemaOps()
    monkeypatch.setattr(na2d_cuda, "cuda_ops", lambda: ops)
    q, k, v = torch.randn(2, 12, 10, 2, 16), torch.randn(2, 12, 10, 1, 16), torch.randn(2, 12, 10, 1, 16)
    if form == "plain":
        backend, nb, stride = na2d_cuda.BACKEND, Neighborhood((5, 3), (2, 1), (False, False)), [1, 1]
    else:
        backend, nb, stride = na2d_cuda.GENERAL, Window((5, 3), (2, 3), (2, 1), (False, False)), [2, 3]
    grad_out = torch.randn_like(q)
    with matmul_tf32(True):
        out, lse = backend.forward(q, k, v, nb, 0.25)
        grads = backend.backward(grad_out, q, k, v, out + 1, lse + 2, nb, 0.25)
    assert [name for name, _ in ops.calls] == ["na2d_fwd", "na2d_bwd"] and len(grads) == 3
    (_, fwd), (_, bwd) = ops.calls
    for bound in (fwd, bwd):
        assert (bound["kernel_size"], bound["stride"], bound["dilation"]) == ([5, 3], stride, [2, 1])
        assert bound["scale"] == 0.25 and bound["allow_tf32"] is True
        for name, tensor in (("query", q), ("key", k), ("value", v)):
            assert torch.equal(bound[name], tensor), name
    assert torch.equal(bwd["grad_out"], grad_out) and torch.equal(bwd["out"], out + 1)
    assert torch.equal(bwd["lse"], lse + 2)


def test_cuda_stride_form_gives_three_or_five_gradients(monkeypatch):
    """As the general Triton backend: dq, dk, dv without additional tokens; with n = 0 of them (what the
    general custom op passes) also their gradients, zero-size, of their shape and dtype."""
    from surge_ops._checks import Window
    from surge_ops.na2d import cuda as na2d_cuda

    monkeypatch.setattr(na2d_cuda, "cuda_ops", SchemaOps)
    q, k = torch.randn(1, 9, 8, 2, 16, dtype=torch.bfloat16), torch.randn(1, 9, 8, 1, 16, dtype=torch.bfloat16)
    window = Window((3, 3), (2, 3), (1, 1), (False, False))
    out, lse = na2d_cuda.GENERAL.forward(q, k, k, window, 0.3)
    assert len(na2d_cuda.GENERAL.backward(out, q, k, k, out, lse, window, 0.3)) == 3
    extra = q.new_zeros(1, 0, 1, 16)
    grads = na2d_cuda.GENERAL.backward(out, q, k, k, out, lse, window, 0.3, extra, extra.clone())
    assert len(grads) == 5
    assert all(g.shape == extra.shape and g.dtype == extra.dtype for g in grads[3:])


@pytest.mark.parametrize("through_custom_op", [False, True])
def test_public_stride_call_with_cuda_reaches_the_stride_form(through_custom_op, monkeypatch):
    """surge_ops.na2d(..., stride=..., backend="cuda") runs the CUDA stride form, forward and backward,
    eagerly and through the general custom op (the extension and the device stood in for)."""
    from surge_ops import _dispatch
    from surge_ops.na2d import cuda as na2d_cuda
    from surge_ops.na2d.op import dispatcher

    ops = SchemaOps()
    monkeypatch.setattr(na2d_cuda, "cuda_ops", lambda: ops)
    monkeypatch.setattr(na2d_cuda, "tensor_refusal", lambda *args: None)
    monkeypatch.setattr(dispatcher.get("cuda"), "unavailable", lambda: None)
    if through_custom_op:
        monkeypatch.setattr(_dispatch, "_MODE_PROBES", None)
    q, k, v = (torch.randn(1, 11, 9, 2, 16, requires_grad=True) for _ in range(3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        out = na2d(q, k, v, (5, 3), stride=(2, 3), dilation=(2, 1), backend="cuda")
    out.sum().backward()
    assert [name for name, _ in ops.calls] == ["na2d_fwd", "na2d_bwd"]
    assert all(bound["stride"] == [2, 3] and bound["dilation"] == [2, 1] for _, bound in ops.calls)
    assert all(t.grad is not None and t.grad.shape == t.shape for t in (q, k, v))


def test_unknown_backend_is_rejected():
    q = torch.randn(1, 9, 9, 1, 8)
    with pytest.raises(ValueError, match="backend"):
        na2d(q, q, q, 3, backend="fastest")


def test_explicit_backend_that_cannot_run_the_call_falls_back_visibly():
    q = torch.randn(1, 9, 9, 1, 8, requires_grad=True)
    with pytest.warns(RuntimeWarning, match="natten.*falling back to 'torch'"):
        out = na2d(q, q, q, 3, backend="natten")
    out.sum().backward()
    assert q.grad is not None


def test_auto_backend_on_cpu_is_exact():
    q, k, v = (torch.randn(2, 11, 10, 2, 16) for _ in range(3))
    torch.testing.assert_close(na2d(q, k, v, 5), na2d(q, k, v, 5, backend="torch"), rtol=1e-5, atol=1e-5)


# ---- bad input: one test each -----------------------------------------------------------------

def qkv(shape=(1, 10, 10, 2, 8), **kw):
    return [torch.randn(shape, **kw) for _ in range(3)]


def test_error_wrong_rank():
    q, k, v = qkv()
    with pytest.raises(ValueError, match="query must be .*5-D"):
        na2d(q[0], k, v, 3)


def test_error_key_value_shape_mismatch():
    """value must match key but in its head dim (NATTEN's head_dim_v, test_na.py), which may differ."""
    q, k, v = qkv()
    with pytest.raises(ValueError, match="value must match key .* in batch, X, Y and heads"):
        na2d(q, k, v[:, :, :9], 3)
    assert na2d(q, k, v[..., :4], 3).shape == (*q.shape[:-1], 4)


def test_error_query_key_shape_mismatch():
    q, k, v = qkv()
    with pytest.raises(ValueError, match="key must match query"):
        na2d(q, k[:, :9], v[:, :9], 3)


def test_error_dtype_mismatch():
    q, k, v = qkv()
    with pytest.raises(TypeError, match="key must have query's dtype"):
        na2d(q, k.double(), v, 3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a second device")
def test_error_device_mismatch():
    q, k, v = qkv()
    with pytest.raises(ValueError, match="key must be on query's device"):
        na2d(q, k.cuda(), v, 3)


def test_error_device_mismatch_meta():
    q, k, v = qkv()
    with pytest.raises(ValueError, match="key must be on query's device cpu, got meta"):
        na2d(q, k.to("meta"), v, 3)


def test_error_kernel_size_below_two():
    q, k, v = qkv()
    with pytest.raises(ValueError, match="kernel_size must be >= 2"):
        na2d(q, k, v, 1)


def test_error_kernel_times_dilation_exceeds_map():
    q, k, v = qkv((1, 10, 20, 1, 8))
    with pytest.raises(ValueError, match=r"kernel_size \* dilation must fit the map's axis 0 of length 10, got 5 \* 3 = 15"):
        na2d(q, k, v, 5, dilation=3)


def test_error_non_floating_dtype():
    q, k, v = (torch.randint(0, 5, (1, 10, 10, 1, 8)) for _ in range(3))
    with pytest.raises(TypeError, match="query must be a floating-point tensor"):
        na2d(q, k, v, 3)


def test_error_kv_heads_do_not_divide_q_heads():
    q = torch.randn(1, 10, 10, 3, 8)
    k = torch.randn(1, 10, 10, 2, 8)
    with pytest.raises(ValueError, match="key must have a number of heads that divides query's 3, got 2 heads"):
        na2d(q, k, k, 3)


def test_error_bad_kernel_size_type():
    q, k, v = qkv()
    with pytest.raises(TypeError, match="kernel_size must be an int or a pair of ints, got 3.0"):
        na2d(q, k, v, 3.0)
    with pytest.raises(ValueError, match=r"kernel_size must be an int or a pair of ints, got \(3, 3, 3\)"):
        na2d(q, k, v, (3, 3, 3))


def test_error_bad_is_causal_type():
    q, k, v = qkv()
    with pytest.raises(TypeError, match="is_causal"):
        na2d(q, k, v, 3, is_causal=1)


def test_error_bad_scale_type():
    q, k, v = qkv()
    with pytest.raises(TypeError, match="scale"):
        na2d(q, k, v, 3, scale="0.1")


def test_plain_eager_calls_bypass_the_custom_op_with_the_same_numbers(monkeypatch):
    """Eager calls run the backend directly (autograd through EagerNa2d); the custom op path, which
    torch.compile takes, gives the same outputs and gradients."""
    from surge_ops.na2d import op as na2d_op

    calls = []
    custom_op = na2d_op.na2d_forward
    monkeypatch.setattr(na2d_op, "na2d_forward", lambda *args: calls.append(args) or custom_op(*args))
    q, k, v = (torch.randn(2, 9, 11, 4, 8, dtype=torch.float64) for _ in range(3))
    k, v = k[..., :2, :], v[..., :2, :]  # GQA: 4 query heads, 2 kv heads
    grad = torch.randn_like(q)
    eager_leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    eager = na2d(*eager_leaves, 5, dilation=(1, 2), backend="torch")
    eager.backward(grad)
    with torch.no_grad():
        inference = na2d(*eager_leaves, 5, dilation=(1, 2), backend="torch")
    assert calls == []
    op_leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    out, _ = custom_op(*op_leaves, [5, 5], [1, 2], [False, False], 8**-0.5, "torch")
    out.backward(grad)
    torch.testing.assert_close(eager, out, rtol=0, atol=0)
    torch.testing.assert_close(inference, out.detach(), rtol=0, atol=0)
    for a, b in zip(eager_leaves, op_leaves):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-12, atol=1e-12)


def test_without_torch_mode_probes_every_call_takes_the_custom_op(monkeypatch):
    """plain_eager relies on private torch probes; a torch without them must still give right answers."""
    from surge_ops import _dispatch
    from surge_ops.na2d import op as na2d_op

    monkeypatch.setattr(_dispatch, "_MODE_PROBES", None)
    calls = []
    custom_op = na2d_op.na2d_forward
    monkeypatch.setattr(na2d_op, "na2d_forward", lambda *args: calls.append(args) or custom_op(*args))
    q = torch.randn(1, 7, 8, 1, 8)
    out = na2d(q, q, q, 3, backend="torch")
    assert len(calls) == 1
    monkeypatch.setattr(_dispatch, "_MODE_PROBES", _dispatch._mode_probes())
    torch.testing.assert_close(out, na2d(q, q, q, 3, backend="torch"), rtol=0, atol=0)


def test_natten_compiles_flex_only_when_the_call_asks(monkeypatch):
    """natten's compiled flex attention is NATTEN's torch_compile argument of the call (no process-wide
    switch on the backend): passed to natten as given, absent otherwise."""
    from surge_ops.na2d.op import dispatcher

    calls = []
    monkeypatch.setattr(natten, "na2d", lambda *args, **kwargs: calls.append(kwargs.get("torch_compile")) or args[0])
    monkeypatch.setattr(dispatcher.get("natten"), "unsupported", lambda *args: None)
    assert not hasattr(dispatcher.get("natten"), "compile_flex")
    q16 = torch.randn(1, 5, 5, 1, 16).bfloat16()
    na2d(q16, q16, q16, 3, backend="natten")
    na2d(q16, q16, q16, 3, backend="natten", torch_compile=True)
    assert calls == [None, True]
