"""na1d / na2d / na3d with NATTEN 0.21's signature: values, lse and gradients against a float64 dense-mask
oracle of NATTEN's rules and against natten itself (its CPU flex backend, forward only), over random cases
of the whole argument space; which backend takes which case; NATTEN's keywords and backend names."""

from __future__ import annotations

import inspect
import random
import re
import subprocess
import sys
import textwrap
import warnings

import pytest
import torch

import surge_ops
from surge_ops import _dispatch, na1d, na2d, na3d
from surge_ops._checks import Neighborhood, Window
from surge_ops.na import op as na_op
from surge_ops.na2d import op as na2d_op

from ..slow import quick_first
from .kernel_checks import poisoned_allocations
from .na_oracle import dense_na

OPS = {1: na1d, 2: na2d, 3: na3d}
TRITON = surge_ops.backends()["na2d"]["triton"] is None
NATTEN = surge_ops.backends()["na2d"]["natten"] is None
needs_triton = pytest.mark.skipif(not TRITON, reason="needs the triton backend (a GPU or TRITON_INTERPRET=1)")
needs_natten = pytest.mark.skipif(not NATTEN, reason="needs natten")


def random_case(rng: random.Random, rank: int | None = None, small: bool = True) -> dict:
    """One random problem over the argument space: rank, per-axis kernel (even ones too), stride
    1..kernel, dilation, causal axes, a map that fits (sizes of no particular divisibility), GQA/MQA
    heads, head dims 16-128 (value's the same, or another: NATTEN's head_dim_v), 0-16 additional tokens."""
    rank = rank or rng.choice([1, 2, 3])
    kernels = {1: [2, 3, 4, 5, 7, 8, 9, 13], 2: [2, 3, 4, 5, 6, 7], 3: [2, 3, 4]}[rank]
    kernel = tuple(rng.choice(kernels) for _ in range(rank))
    dilation = tuple(rng.choice([1, 1, 2, 3] if rank < 3 else [1, 1, 2]) for _ in range(rank))
    stride = tuple(rng.randint(1, k) for k in kernel)
    causal = tuple(rng.random() < 0.3 for _ in range(rank))
    slack = {1: 40, 2: 7, 3: 2}[rank] if small else {1: 200, 2: 20, 3: 5}[rank]
    spatial = tuple(k * d + rng.randint(0, slack) for k, d in zip(kernel, dilation))
    heads = rng.choice([1, 2, 3, 4])
    kv_heads = rng.choice([h for h in range(1, heads + 1) if heads % h == 0])
    return dict(rank=rank, batch=rng.randint(1, 2), heads=heads, kv_heads=kv_heads,
                dim=rng.choice([16, 32, 64, 128] if small else [16, 32, 64, 128]), spatial=spatial,
                kernel=kernel, stride=stride, dilation=dilation, causal=causal,
                extra=rng.choice([0, 0, 1, 2, 5, 16]), scale=rng.choice([None, None, 0.3, 0.0]),
                value_dim=rng.choice([None, None, None, 8, 48]))  # None: value's head dim is the key's


def case_id(c: dict) -> str:
    return ("r{rank}s{spatial}k{kernel}t{stride}d{dilation}c{causal}h{heads}/{kv_heads}D{dim}n{extra}"
            .format(**c).replace(" ", "") + (f"Dv{c['value_dim']}" if c.get("value_dim") else ""))


def make_inputs(case: dict, dtype=torch.float64, seed: int = 0, requires_grad: bool = False):
    """Fresh random (q, k, v, additional keys, additional values); the additional ones None when n = 0."""
    g = torch.Generator().manual_seed(seed)
    B, D, spatial = case["batch"], case["dim"], case["spatial"]

    def rand(*shape):
        return torch.randn(*shape, generator=g, dtype=dtype).requires_grad_(requires_grad)

    Dv = case.get("value_dim") or D
    q = rand(B, *spatial, case["heads"], D)
    k, v = rand(B, *spatial, case["kv_heads"], D), rand(B, *spatial, case["kv_heads"], Dv)
    n = case["extra"]
    extra = (rand(B, n, case["kv_heads"], D), rand(B, n, case["kv_heads"], Dv)) if n else (None, None)
    return q, k, v, *extra


def positional(case: dict, q, k, v, ak, av):
    """The call as written against natten: query, key, value, kernel_size, stride, dilation, is_causal,
    scale, additional_keys, additional_values, in NATTEN's positional order."""
    return (q, k, v, case["kernel"], case["stride"], case["dilation"], case["causal"], case["scale"], ak, av)


def keywords(case: dict, q, k, v, ak, av) -> dict:
    return dict(query=q, key=k, value=v, kernel_size=case["kernel"], stride=case["stride"], dilation=case["dilation"],
                is_causal=case["causal"], scale=case["scale"], additional_keys=ak, additional_values=av)


def oracle(case, q, k, v, ak, av):
    return dense_na(q, k, v, case["kernel"], case["stride"], case["dilation"], case["causal"], case["scale"], ak, av)


SWEEP = [random_case(random.Random(i)) for i in range(160)]


# ---- the signature ---------------------------------------------------------------------------------


@needs_natten
@pytest.mark.parametrize("rank", [1, 2, 3])
def test_signature_is_nattens(rank):
    import natten

    ours = inspect.signature(OPS[rank]).parameters
    theirs = inspect.signature(getattr(natten, f"na{rank}d")).parameters
    assert [(p.name, p.kind, p.default) for p in ours.values()] == [(p.name, p.kind, p.default) for p in theirs.values()]


# ---- values, lse and gradients against the float64 oracle ------------------------------------------


@pytest.mark.parametrize("case", quick_first(SWEEP, 12), ids=case_id)
def test_matches_the_dense_oracle_values_lse_and_gradients(case):
    q, k, v, ak, av = make_inputs(case, requires_grad=True, seed=hash(case_id(case)) % 2**31)
    out, lse = OPS[case["rank"]](*positional(case, q, k, v, ak, av), backend="torch", return_lse=True)
    want_out, want_lse = oracle(case, q, k, v, ak, av)
    torch.testing.assert_close(out, want_out, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(lse, want_lse, rtol=1e-10, atol=1e-10)
    leaves = [t for t in (q, k, v, ak, av) if t is not None]
    cotangent = torch.randn_like(out)
    for got, want in zip(torch.autograd.grad(out, leaves, cotangent), torch.autograd.grad(want_out, leaves, cotangent)):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("case", quick_first(SWEEP[60:], 3), ids=case_id)
def test_keyword_and_positional_calls_agree(case):
    tensors = make_inputs(case, seed=1)
    fn = OPS[case["rank"]]
    torch.testing.assert_close(fn(*positional(case, *tensors)), fn(**keywords(case, *tensors)), rtol=0, atol=0)


def test_gradcheck_through_the_general_custom_op():
    q, k, v, ak, av = (torch.randn(*s, dtype=torch.float64, requires_grad=True)
                       for s in ((1, 6, 5, 2, 4), (1, 6, 5, 1, 4), (1, 6, 5, 1, 4), (1, 3, 1, 4), (1, 3, 1, 4)))
    args = ([3, 2], [2, 2], [1, 2], [True, False], 0.5, "torch")
    torch.autograd.gradcheck(lambda *t: na_op.na_forward(*t, *args)[0], (q, k, v, ak, av))


@pytest.mark.parametrize("rank", [1, 2, 3])
def test_fp32_matches_float64(rank):
    case = random_case(random.Random(1000 + rank), rank)
    case.update(extra=3, dim=32, scale=None)
    q, k, v, ak, av = make_inputs(case, torch.float32, requires_grad=True)
    out = OPS[rank](*positional(case, q, k, v, ak, av))
    want, _ = oracle(case, *(t.detach().double() for t in (q, k, v, ak, av)))
    assert (out.double() - want).norm() / want.norm() < 1e-5


# ---- against natten (its CPU flex backend, forward) ------------------------------------------------


def natten_call(rank, *args, **kwargs):
    import natten

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return getattr(natten, f"na{rank}d")(*args, **kwargs)


# natten's CPU backend (flex attention) needs value's head dim to be key's
NATTEN_SWEEP = [dict(random_case(random.Random(500 + i)), scale=random.Random(i).choice([None, 0.3]), value_dim=None)
                for i in range(60)]


@needs_natten
@pytest.mark.parametrize("case", quick_first(NATTEN_SWEEP, 6), ids=case_id)
def test_matches_natten_fp32_called_as_natten_is(case):
    """The same call, positional for one half of the sweep and keyword for the other, to natten and to us."""
    tensors = make_inputs(case, torch.float32, seed=7)  # fresh, detached: natten has no CPU backward
    rank = case["rank"]
    if NATTEN_SWEEP.index(case) % 2:
        args, kwargs = positional(case, *tensors), {}
    else:
        args, kwargs = (), keywords(case, *tensors)
    out, lse = OPS[rank](*args, **kwargs, return_lse=True)
    want_out, want_lse = natten_call(rank, *args, **kwargs, return_lse=True)
    torch.testing.assert_close(out, want_out, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(lse, want_lse, rtol=1e-5, atol=1e-5)
    assert lse.dtype == want_lse.dtype == torch.float32 and lse.shape == want_lse.shape


@needs_natten
@pytest.mark.parametrize("case", quick_first(NATTEN_SWEEP[30:], 1), ids=case_id)
def test_matches_natten_bf16(case):
    tensors = make_inputs(case, torch.bfloat16, seed=3)
    out = OPS[case["rank"]](*positional(case, *tensors))
    want = natten_call(case["rank"], *positional(case, *tensors))
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), want.float(), rtol=2e-2, atol=2e-2)


@needs_natten
@pytest.mark.parametrize("rank", [1, 2, 3])
def test_natten_backend_delegates_everything(rank):
    """backend='natten' runs natten itself with the call's stride, additional tokens and return_lse."""
    case = random_case(random.Random(900 + rank), rank)
    case.update(extra=4, scale=0.25, value_dim=None)
    tensors = make_inputs(case, torch.float32, seed=5)
    out, lse = OPS[rank](*positional(case, *tensors), backend="natten", return_lse=True)
    want_out, want_lse = oracle(case, *(t.double() for t in tensors))
    torch.testing.assert_close(out.double(), want_out, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(lse.double(), want_lse, rtol=1e-5, atol=1e-5)


# ---- NATTEN's rules, checked without the oracle --------------------------------------------------


def test_stride_equal_to_kernel_is_blocked_attention():
    """stride = kernel, non-causal, blocks dividing the axis: each block attends to itself only."""
    q, k, v = (torch.randn(2, 12, 10, 2, 8, dtype=torch.float64) for _ in range(3))
    out = na2d(q, k, v, (4, 5), (4, 5))
    blocks = lambda t: t.reshape(2, 3, 4, 2, 5, 2, 8).permute(0, 1, 3, 5, 2, 4, 6).reshape(2, 6, 2, 20, 8)
    attn = torch.softmax(blocks(q) @ blocks(k).transpose(-1, -2) * 8**-0.5, -1) @ blocks(v)
    want = attn.reshape(2, 3, 2, 2, 4, 5, 8).permute(0, 1, 4, 2, 5, 3, 6).reshape(q.shape)
    torch.testing.assert_close(out, want)


@pytest.mark.parametrize("stride", [1, 3])
def test_causal_1d_with_the_whole_axis_is_causal_attention(stride):
    """kernel = L, causal: every query sees every earlier key (natten takes its causal FMHA here)."""
    q, k, v = (torch.randn(1, 17, 2, 8, dtype=torch.float64) for _ in range(3))
    out = na1d(q, k, v, 17, stride, is_causal=True)
    want = torch.nn.functional.scaled_dot_product_attention(*(t.transpose(1, 2) for t in (q, k, v)), is_causal=True)
    torch.testing.assert_close(out, want.transpose(1, 2))


def test_whole_map_without_causal_is_self_attention_with_the_additional_tokens():
    q, k, v = (torch.randn(1, 3, 4, 5, 2, 8, dtype=torch.float64) for _ in range(3))
    ak, av = (torch.randn(1, 6, 2, 8, dtype=torch.float64) for _ in range(2))
    out = na3d(q, k, v, (3, 4, 5), 2, additional_keys=ak, additional_values=av)
    flat = lambda t: t.reshape(1, -1, 2, 8)
    keys, values = torch.cat([flat(k), ak], 1), torch.cat([flat(v), av], 1)
    want = torch.nn.functional.scaled_dot_product_attention(flat(q).transpose(1, 2), keys.transpose(1, 2),
                                                            values.transpose(1, 2))
    torch.testing.assert_close(out, want.transpose(1, 2).reshape(q.shape))


def test_scale_zero_is_honoured():
    """scale 0: uniform weights over the window and the additional tokens (natten reads 0 as its default)."""
    q, k, v = (torch.randn(1, 9, 1, 4, dtype=torch.float64) for _ in range(3))
    ak, av = (torch.randn(1, 2, 1, 4, dtype=torch.float64) for _ in range(2))
    out = na1d(q, k, v, 3, scale=0.0, additional_keys=ak, additional_values=av)
    assert torch.allclose(out[0, 0], (v[0, :3].sum(0) + av[0].sum(0)) / 5)


# ---- which backend takes which case -----------------------------------------------------------------


def general_args(q, window, extra=0):
    e = q.new_zeros(q.shape[0], extra, *q.shape[-2:])
    return (q, q, q, window, 0.3, e, e.clone())


def test_the_kernels_that_take_the_general_case_and_those_that_say_why_not():
    """The CUDA kernels take the plain case and, by name, non-causal strided 2-D calls without additional
    keys/values, and say why not the rest (naming what runs it); the TMA main loop takes the plain case
    only; the Triton backend takes every call (na1d/na2d/na3d, stride, additional keys: na/triton.py);
    on the CPU backend=None runs the reference."""
    q = torch.randn(1, 9, 9, 1, 16)
    args = general_args(q, Window((3, 3), (2, 1), (1, 1), (False, False)), 5)
    reason = na2d_op.dispatcher.get("cuda").unsupported(*args)
    assert "5 additional keys/values" in reason and "the Triton general kernels" in reason
    assert "torch reference run it" in reason
    reason = na2d_op.dispatcher.get("triton-tma").unsupported(*args)
    assert "stride (2, 1)" in reason and "5 additional keys/values" in reason and "torch reference runs it" in reason
    assert na2d_op.dispatcher.get("triton").unsupported(*args) is None
    assert na2d_op.dispatcher.explain(*args)["torch"] is None
    assert na2d_op.dispatcher.select(None, *args).name == "torch"
    na1d_reasons = na_op.DISPATCHERS[1].explain(*general_args(q[:, 0], Window((3,), (1,), (1,), (False,))))
    assert "no na1d yet" in na1d_reasons["cuda"] and na1d_reasons["torch"] is None
    assert na_op.DISPATCHERS[1].get("triton").unsupported(*general_args(q[:, 0], Window((3,), (1,), (1,), (False,)))) \
        is None
    report = surge_ops.backends()
    assert set(report) >= {"na1d", "na2d", "na3d"} and "no na3d yet" in report["na3d"]["cuda"]


@pytest.mark.parametrize("rank", [1, 2, 3])
def test_value_head_dim_may_differ_from_keys(rank):
    """NATTEN's head_dim_v: out takes value's head dim; values, lse and gradients equal the float64 oracle
    with stride, GQA and additional tokens; the kernels refuse it by name (they need one head dim) and
    a plain-looking na2d call with it leaves the 2-D kernels for the general path."""
    case = random_case(random.Random(70 + rank), rank)
    case.update(extra=3, heads=4, kv_heads=2, dim=16, value_dim=40, scale=None)
    q, k, v, ak, av = make_inputs(case, requires_grad=True)
    out, lse = OPS[rank](*positional(case, q, k, v, ak, av), return_lse=True)
    want_out, want_lse = oracle(case, q, k, v, ak, av)
    assert out.shape == (*q.shape[:-1], 40)
    torch.testing.assert_close(out, want_out, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(lse, want_lse, rtol=1e-10, atol=1e-10)
    cotangent = torch.randn_like(out)
    grads = torch.autograd.grad(out, (q, k, v, ak, av), cotangent)
    want = torch.autograd.grad(want_out, (q, k, v, ak, av), cotangent)
    for name, got, expected in zip(("q", "k", "v", "ak", "av"), grads, want):
        assert got.shape == expected.shape, name
        torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-9, msg=name)
    window = Window(case["kernel"], case["stride"], case["dilation"], case["causal"])
    qf, kf, vf = (t.detach().float() for t in (q, k, v))
    args = (qf, kf, vf, window, 0.3, *(t.new_zeros(t.shape[0], 0, *t.shape[-2:]) for t in (kf, vf)))
    reason = na_op.DISPATCHERS[rank].get("triton").unsupported(*args)
    assert reason.startswith("the Triton kernels need value's head_dim to be key's (16), got 40"), reason
    if rank == 2:
        assert na2d_op.dispatcher.get("cuda").unsupported(*args).startswith(
            "the CUDA kernels need value's head_dim to be key's (16), got 40; the torch reference runs it")
        q2, k2, v2 = (t.detach() for t in (q, k, v))
        plain = na2d(q2, k2, v2, 3)
        torch.testing.assert_close(plain, dense_na(q2, k2, v2, (3, 3))[0], rtol=1e-10, atol=1e-10)


def cuda_available_here(monkeypatch):
    """na2d's cuda backend as though the extension were built and a GPU present: its refusals of the
    call itself still apply (tensors on the CPU included)."""
    monkeypatch.setattr(na2d_op.dispatcher.get("cuda"), "unavailable", lambda: None)


def test_cuda_stride_call_on_cpu_tensors_is_refused_with_the_device_reason(monkeypatch):
    cuda_available_here(monkeypatch)
    q = torch.randn(1, 9, 9, 1, 16)
    with pytest.warns(RuntimeWarning, match=r"backend='cuda' cannot run this call \(tensors are on cpu, the CUDA "
                                            r"kernels need a CUDA device\); falling back to 'torch'"):
        out = na2d(q, q, q, 3, stride=2, backend="cuda")
    torch.testing.assert_close(out, na2d(q, q, q, 3, stride=2, backend="torch"), rtol=0, atol=0)


@pytest.mark.parametrize("what", ["additional keys", "causal axis"])
def test_cuda_stride_form_refuses_what_its_kernels_lack_naming_what_runs_it(what, monkeypatch):
    """Additional keys/values and causal axes: refused before the device is looked at, so the reason is
    the same on every machine."""
    cuda_available_here(monkeypatch)
    q, e = torch.randn(1, 9, 9, 1, 16), torch.randn(1, 5, 1, 16)
    call, named = {"additional keys": (dict(additional_keys=e, additional_values=e), "5 additional keys/values"),
                   "causal axis": (dict(is_causal=(True, False)), "causal neighbourhoods")}[what]
    instead = re.escape("; the Triton general kernels (backend='triton') or the torch reference run it")
    with pytest.warns(RuntimeWarning, match=f"backend='cuda' cannot run this call \\({named} .*{instead}\\)"):
        out = na2d(q, q, q, 3, stride=2, backend="cuda", **call)
    torch.testing.assert_close(out, na2d(q, q, q, 3, stride=2, backend="torch", **call), rtol=0, atol=0)


def test_automatic_selection_takes_the_cuda_stride_form_first(monkeypatch):
    """backend=None and NATTEN's kernel names take the CUDA stride form for the strided calls it runs
    (it measured faster than the Triton general kernels), and the plain backend for plain calls."""
    from surge_ops.na2d import cuda as na2d_cuda

    cuda_available_here(monkeypatch)
    monkeypatch.setattr(na2d_cuda, "tensor_refusal", lambda *args: None)  # these CPU tensors as if on a GPU
    dispatcher = na2d_op.dispatcher
    q = torch.randn(1, 9, 9, 1, 16)
    strided = general_args(q, Window((3, 3), (2, 3), (1, 1), (False, False)))
    causal = general_args(q, Window((3, 3), (2, 3), (1, 1), (True, False)))
    plain = (q, q, q, Neighborhood((3, 3), (1, 1), (False, False)), 0.3)
    assert dispatcher.explain(*strided)["cuda"] is None
    assert dispatcher.select(None, *strided).name == "cuda"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert dispatcher.select_alias("cutlass-fna", _dispatch.KERNEL_PREFERENCE, *strided).name == "cuda"
    assert "causal" in dispatcher.explain(*causal)["cuda"]
    assert dispatcher.select(None, *causal).name != "cuda"
    assert dispatcher.explain(*plain)["cuda"] is None and dispatcher.select(None, *plain).name == "cuda"


@needs_triton
def test_explicit_triton_runs_a_general_call():
    """backend="triton" on a strided call runs the general kernels (no fallback): the reference's result."""
    import warnings

    q = torch.randn(1, 9, 9, 1, 16)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        out = na2d(q, q, q, 3, 2, backend="triton")
    torch.testing.assert_close(out, na2d(q, q, q, 3, 2, backend="torch"), rtol=1e-5, atol=1e-6)


@needs_triton
def test_return_lse_from_the_triton_kernels():
    """The plain case on the Triton kernels returns their lse (from NaN-poisoned buffers), equal to the reference's."""
    q, k, v = (torch.randn(2, 11, 10, 2, 16) for _ in range(3))
    with poisoned_allocations():
        out, lse = na2d(q, k, v, (3, 5), dilation=(2, 1), is_causal=(False, True), backend="triton", return_lse=True)
    want_out, want_lse = na2d(q, k, v, (3, 5), dilation=(2, 1), is_causal=(False, True), backend="torch", return_lse=True)
    torch.testing.assert_close(out, want_out, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(lse, want_lse, rtol=1e-5, atol=1e-5)


def test_reference_gradients_come_from_poisoned_buffers():
    case = random_case(random.Random(77), 3)
    case.update(extra=2)
    q, k, v, ak, av = make_inputs(case, requires_grad=True)
    with poisoned_allocations():
        out = na3d(*positional(case, q, k, v, ak, av))
        grads = torch.autograd.grad(out, (q, k, v, ak, av), torch.randn_like(out))
    assert all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("rank", [1, 2, 3])
def test_lse_carries_no_gradient_as_nattens(rank):
    case = random_case(random.Random(40 + rank), rank)
    q, k, v, ak, av = make_inputs(case, requires_grad=True)
    out, lse = OPS[rank](*positional(case, q, k, v, ak, av), return_lse=True)
    assert out.requires_grad and not lse.requires_grad


def test_eager_path_and_general_custom_op_agree(monkeypatch):
    """Eager calls run the backend directly (EagerNa); the custom op, which torch.compile takes, gives
    the same numbers; without torch's mode probes every call takes the custom op."""
    case = random_case(random.Random(3), 2)
    case.update(extra=3, stride=(2, 1))
    q, k, v, ak, av = make_inputs(case, requires_grad=True)
    calls = []
    custom_op = na_op.na_forward
    monkeypatch.setattr(na_op, "na_forward", lambda *args: calls.append(args) or custom_op(*args))
    eager = na2d(*positional(case, q, k, v, ak, av))
    cotangent = torch.randn_like(eager)
    eager_grads = torch.autograd.grad(eager, (q, k, v, ak, av), cotangent)
    assert calls == []
    monkeypatch.setattr(_dispatch, "_MODE_PROBES", None)
    through_op = na2d(*positional(case, q, k, v, ak, av))
    op_grads = torch.autograd.grad(through_op, (q, k, v, ak, av), cotangent)
    assert len(calls) == 1
    torch.testing.assert_close(eager, through_op, rtol=0, atol=0)
    for a, b in zip(eager_grads, op_grads):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("rank,extra", [(1, 4), (3, 0)])
def test_opcheck_general_forward_and_backward(rank, extra):
    case = random_case(random.Random(60 + rank), rank)
    case.update(extra=extra, dim=16)
    q, k, v, ak, av = make_inputs(case, torch.float32)
    if ak is None:
        ak, av = (q.new_zeros(q.shape[0], 0, *t.shape[-2:]) for t in (k, v))
    params = (list(case["kernel"]), list(case["stride"]), list(case["dilation"]), list(case["causal"]), 0.3, "torch")
    tensors = (q, k, v, ak, av)
    torch.library.opcheck(na_op.na_forward, (*(t.clone().requires_grad_() for t in tensors), *params))
    out, lse = na_op.na_forward(*tensors, *params)
    torch.library.opcheck(na_op.na_backward, (torch.randn_like(out), *tensors, out, lse, *params))


@pytest.mark.slow
def test_torch_compile_fullgraph_general_calls():
    q1 = torch.randn(2, 30, 2, 16, requires_grad=True)
    extra = torch.randn(2, 3, 2, 16, requires_grad=True)

    def block(x, e):
        return na1d(x, x, x, 7, 3, 2, True, None, e, e).sum() + na3d(x.view(2, 5, 3, 2, 2, 16), *(x.view(2, 5, 3, 2, 2, 16),) * 2,
                                                                    (3, 2, 2), (2, 1, 2)).sum()

    compiled = torch.compile(block, fullgraph=True)
    got, want = compiled(q1, extra), block(q1, extra)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-4)
    for a, b in zip(torch.autograd.grad(got, (q1, extra)), torch.autograd.grad(want, (q1, extra))):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


# ---- NATTEN's backend names and performance keywords ----------------------------------------------


PERFORMANCE = {
    1: dict(q_tile_shape=(64,), kv_tile_shape=(64,), backward_q_tile_shape=(64,), backward_kv_tile_shape=(64,),
            backward_kv_splits=(2,), backward_use_pt_reduction=True, run_persistent_kernel=False,
            kernel_schedule="coop", torch_compile=True, attention_kwargs={"backend": "flex-fmha", "q_tile_size": 64}),
    2: dict(q_tile_shape=(8, 8), kv_tile_shape=(8, 8), backward_kv_splits=(1, 2), kernel_schedule="pp",
            attention_kwargs={"kernel_schedule": "non", "torch_compile": False}),
    3: dict(q_tile_shape=(4, 4, 4), kv_tile_shape=(2, 4, 8), backward_use_pt_reduction=True),
}


@pytest.mark.parametrize("rank", [1, 2, 3])
def test_performance_keywords_change_no_result(rank):
    case = random_case(random.Random(rank), rank)
    tensors = make_inputs(case)
    plain = OPS[rank](*positional(case, *tensors))
    tuned = OPS[rank](*positional(case, *tensors), **PERFORMANCE[rank])
    torch.testing.assert_close(tuned, plain, rtol=0, atol=0)


@needs_natten
def test_performance_keywords_and_flex_name_reach_natten(monkeypatch):
    import natten

    seen = []
    monkeypatch.setattr(natten, "na2d", lambda *args, **kwargs: seen.append(kwargs) or args[0])
    q = torch.randn(1, 9, 9, 1, 16)
    na2d(q, q, q, 3, 2, backend="natten", **PERFORMANCE[2])
    assert seen[-1]["stride"] == (2, 2) and seen[-1]["q_tile_shape"] == (8, 8) and seen[-1]["kernel_schedule"] == "pp"
    assert "backend" not in seen[-1]
    na2d(q, q, q, 3, backend="flex-fna")
    assert seen[-1]["backend"] == "flex-fna"


def test_nattens_kernel_names_map_to_our_fastest_kernel_or_fall_back_visibly():
    q = torch.randn(1, 9, 9, 1, 16)
    for name in ("cutlass-fna", "hopper-fna", "blackwell-fna"):
        with pytest.warns(RuntimeWarning, match=f"backend='{name}' maps to 'cuda' or 'triton'.*falling back to 'torch'"):
            out = na2d(q, q, q, 3, backend=name)  # on this CPU: no compiled kernel, the interpreter is never automatic
        torch.testing.assert_close(out, na2d(q, q, q, 3, backend="torch"), rtol=0, atol=0)


def test_select_alias_takes_the_first_backend_that_runs_the_call():
    class Stub:
        def __init__(self, name, reason=None):
            self.name, self.reason = name, reason

        def unavailable(self):
            return None

        def unsupported(self, *args):
            return self.reason

    dispatcher = _dispatch.Dispatcher("toy")
    for backend in (Stub("fast", "no"), Stub("second"), Stub("torch")):
        dispatcher.register(backend)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert dispatcher.select_alias("alias", ("fast", "second"), 1).name == "second"
    with pytest.warns(RuntimeWarning, match="alias.*fast: no.*falling back to 'second'"):
        assert dispatcher.select_alias("alias", ("fast",), 1).name == "second"


def test_empty_batch_with_every_kind_of_call():
    q = torch.randn(0, 6, 5, 2, 8, requires_grad=True)
    e = torch.randn(0, 3, 2, 8, requires_grad=True)
    for kwargs in ({}, {"stride": 2}, {"additional_keys": e, "additional_values": e}, {"backend": "cutlass-fna"}):
        out, lse = na2d(q, q, q, 3, return_lse=True, **kwargs)
        assert out.shape == q.shape and lse.shape == q.shape[:-1]
        out.sum().backward()


# ---- bad arguments ---------------------------------------------------------------------------------


def valid(rank=2):
    q = torch.randn(1, *(8,) * rank, 2, 8)
    return dict(query=q, key=q.clone(), value=q.clone(), kernel_size=3)


def extra(n=3, heads=2, dim=8, **kw):
    return torch.randn(1, n, heads, dim, **kw)


BAD = [
    (2, {"stride": 0}, ValueError, "stride must be >= 1 on every axis, got 0"),
    (2, {"stride": 4}, ValueError, r"stride must be <= kernel_size \(3, 3\) on every axis, got 4"),
    (2, {"stride": 1.5}, TypeError, "stride must be an int or a pair of ints, got 1.5"),
    (2, {"stride": (1, 2, 1)}, ValueError, r"stride must be an int or a pair of ints, got \(1, 2, 1\)"),
    (1, {"kernel_size": (3, 3)}, ValueError, r"kernel_size must be an int or a 1-tuple of ints, got \(3, 3\)"),
    (3, {"is_causal": (True, False)}, ValueError, r"is_causal must be a bool or a triple of bools"),
    (3, {"dilation": 3}, ValueError, r"kernel_size \* dilation must fit the map's axis 0 of length 8, got 3 \* 3 = 9"),
    (1, {"query": torch.randn(1, 8, 8, 2, 8)}, ValueError, r"query must be \[batch, L, heads, head_dim\] \(4-D\)"),
    (3, {"key": torch.randn(1, 8, 8, 7, 2, 8)}, ValueError, r"key must match query \(1, 8, 8, 8, 2, 8\) in batch, X, Y, Z"),
    (2, {"additional_keys": extra()}, ValueError, "additional_keys and additional_values must both be tensors or both be None"),
    (2, {"additional_keys": extra(heads=1), "additional_values": extra(heads=1)}, ValueError,
     r"additional_keys must be \[batch, n, heads_kv, head_dim\] = \[1, n, 2, 8\] \(key's\)"),
    (2, {"additional_keys": extra(), "additional_values": extra(n=4)}, ValueError,
     r"additional_values must hold additional_keys' 3 tokens, got shape \(1, 4, 2, 8\)"),
    (2, {"additional_keys": extra(), "additional_values": extra(dim=4)}, ValueError,
     r"additional_values must be \[batch, n, heads_kv, head_dim\] = \[1, n, 2, 8\] \(value's\)"),
    (2, {"value": torch.randn(1, 8, 8, 1, 8)}, ValueError, r"value must match key \(1, 8, 8, 2, 8\) in batch, X, Y and heads"),
    (1, {"value": torch.randn(1, 8, 2, 0)}, ValueError, r"value must have head_dim >= 1, got shape \(1, 8, 2, 0\)"),
    (2, {"additional_keys": extra(dtype=torch.float64), "additional_values": extra(dtype=torch.float64)}, TypeError,
     "additional_keys must have key's dtype torch.float32"),
    (2, {"additional_keys": [1.0], "additional_values": extra()}, TypeError, "additional_keys must be a torch.Tensor"),
    (2, {"additional_keys": extra().to("meta"), "additional_values": extra().to("meta")}, ValueError,
     "additional_keys must be on key's device cpu"),
    (2, {"return_lse": 1}, TypeError, r"return_lse must be a bool \(true or false\), got 1"),
    (2, {"q_tile_shape": (8,), "kv_tile_shape": (8, 8)}, ValueError, r"q_tile_shape must be None or a tuple of 2 ints >= 1"),
    (2, {"q_tile_shape": (8, 8)}, ValueError, "q_tile_shape and kv_tile_shape must be given together or not at all"),
    (3, {"backward_q_tile_shape": (2, 2, 2)}, ValueError, "backward_q_tile_shape and backward_kv_tile_shape must be given together"),
    (2, {"backward_kv_splits": (0, 1)}, ValueError, r"backward_kv_splits must be None or a tuple of 2 ints >= 1"),
    (2, {"kernel_schedule": "fast"}, ValueError, "kernel_schedule must be one of 'non', 'coop', 'pp', got 'fast'"),
    (2, {"torch_compile": "yes"}, TypeError, "torch_compile must be a bool"),
    (2, {"run_persistent_kernel": None}, TypeError, "run_persistent_kernel must be a bool"),
    (2, {"backward_use_pt_reduction": 1}, TypeError, "backward_use_pt_reduction must be a bool"),
    (2, {"attention_kwargs": [("backend", None)]}, TypeError, "attention_kwargs must be a mapping"),
    (2, {"attention_kwargs": {"is_causal": True}}, ValueError, "attention_kwargs.is_causal is not a keyword natten.attention takes"),
    (2, {"attention_kwargs": {"backend": "cutlass-fna"}}, ValueError, "attention_kwargs.backend must be one of 'cutlass-fmha'"),
    (2, {"attention_kwargs": {"q_tile_size": 0}}, ValueError, "attention_kwargs.q_tile_size must be an int >= 1"),
    (2, {"backend": "cutlass"}, ValueError, r"unknown backend='cutlass'; choose one of \[.*'cutlass-fna', 'hopper-fna'"),
    (1, {"backend": "flex"}, ValueError, r"na1d: unknown backend='flex'"),
]


@pytest.mark.parametrize("rank, override, error, message", BAD, ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD)])
def test_bad_argument_is_refused_by_name(rank, override, error, message):
    args = valid(rank)
    args.update(override)
    with pytest.raises(error, match=message):
        OPS[rank](**args)


def test_none_means_nattens_default_for_stride_dilation_and_is_causal():
    q = torch.randn(1, 8, 8, 2, 8)
    torch.testing.assert_close(na2d(q, q, q, 3, None, None, None), na2d(q, q, q, 3), rtol=0, atol=0)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_plain_na2d_on_cuda_still_takes_a_kernel():
    q = torch.randn(1, 16, 16, 2, 32, device="cuda")
    nb = Neighborhood((3, 3), (1, 1), (False, False))
    assert na2d_op.dispatcher.select(None, q, q, q, nb, 0.3).name in ("cuda", "triton")


VOLUME_PROBE = textwrap.dedent("""
    import resource, torch, surge_ops
    q = torch.randn(1, 64, 64, 32, 1, 16)
    e = torch.randn(1, 16, 1, 16)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = surge_ops.na3d(q, q, q, 3, 2, additional_keys=e, additional_values=e)
    assert out.shape == q.shape and torch.isfinite(out).all()
    print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024)
""")


@pytest.mark.slow
def test_large_volume_reference_stays_chunked():
    """A 64 x 64 x 32 volume (131072 queries; its N x N scores alone would be 64 GiB in fp32) with
    27-key windows and 16 additional tokens runs in well under 1 GiB: windows are gathered a few rows at a time."""
    done = subprocess.run([sys.executable, "-c", VOLUME_PROBE], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    extra = int(done.stdout.strip().splitlines()[-1])
    assert extra < 2**30, f"reference used {extra / 2**30:.2f} GiB extra"
