"""NATTEN 0.17's unfused ops (na{1,2,3}d_qk / _av, rpb, additional keys/values, the older names) on the torch
and Triton backends: values and gradients against a float64 plain-loop transcription of NATTEN 0.17's
semantics (``na_unfused_oracle.py``), a NAT-style block against dense attention with an explicit mask,
opcheck, every GPU tile bounds-checked under the interpreter, the checks NATTEN 0.17 makes, dispatch."""

from __future__ import annotations

import inspect
import math
import random
import warnings

import pytest
import torch

import surge_ops
from surge_ops import _dispatch
from surge_ops.na_unfused import op as unfused_op

from ..slow import PARTS, part, quick_first
from . import na_unfused_oracle as oracle
from .kernel_checks import poisoned_allocations, rel_err
from .triton_bounds import bounds_checked, interpreter_builder

QK = {1: surge_ops.na1d_qk, 2: surge_ops.na2d_qk, 3: surge_ops.na3d_qk}
AV = {1: surge_ops.na1d_av, 2: surge_ops.na2d_av, 3: surge_ops.na3d_av}
TRITON = surge_ops.backends()["na2d_qk"]["triton"] is None
BACKENDS = ["torch", pytest.param("triton", marks=pytest.mark.skipif(not TRITON,
                                                           reason="needs a GPU or TRITON_INTERPRET=1"))]


@pytest.fixture(autouse=True)
def poisoned_buffers():
    """Every buffer either backend leaves to be written is NaN-filled first."""
    with poisoned_allocations():
        yield


def random_case(rng: random.Random, rank: int | None = None) -> dict:
    """Odd kernels (NATTEN 0.17's unfused ops take no even one), per-axis dilation and causal axes, a bias
    where no axis is causal, 0-3 additional tokens, batch and heads > 1, maps no tile divides."""
    rank = rank or rng.choice([1, 2, 3])
    kernel = tuple(rng.choice({1: [3, 5, 7, 9], 2: [3, 5, 7], 3: [3, 3, 5]}[rank]) for _ in range(rank))
    dilation = tuple(rng.choice([1, 1, 2, 3] if rank < 3 else [1, 1, 2]) for _ in range(rank))
    causal = tuple(rng.random() < 0.25 for _ in range(rank))
    slack = {1: 14, 2: 4, 3: 1}[rank]
    spatial = tuple(k * d + rng.randint(0, slack) for k, d in zip(kernel, dilation))
    while math.prod(spatial) * math.prod(kernel) > 6000:  # the oracle's loops: (query, slot) pairs
        axis = max(range(rank), key=lambda a: spatial[a] // kernel[a])
        dilation = tuple(1 if a == axis else d for a, d in enumerate(dilation))
        spatial = tuple(kernel[a] if a == axis else s for a, s in enumerate(spatial))
    return dict(rank=rank, batch=rng.randint(1, 2), heads=rng.randint(1, 3), dim=rng.choice([8, 16, 20, 32]),
                spatial=spatial, kernel=kernel, dilation=dilation, causal=causal,
                bias=not any(causal) and rng.random() < 0.75, extra=rng.choice([0, 0, 1, 3]))


def case_id(c: dict) -> str:
    return ("r{rank}s{spatial}k{kernel}d{dilation}c{causal}b{batch}h{heads}D{dim}rpb{bias}n{extra}"
            .format(**c).replace(" ", ""))


def make_inputs(case: dict, dtype=torch.float64, seed: int = 0, requires_grad: bool = False) -> dict:
    g = torch.Generator().manual_seed(seed)
    B, H, D, n = case["batch"], case["heads"], case["dim"], case["extra"]

    def rand(*shape, scale=1.0):
        return (torch.randn(*shape, generator=g, dtype=dtype) * scale).requires_grad_(requires_grad)

    K = math.prod(case["kernel"])
    return dict(
        query=rand(B, H, *case["spatial"], D, scale=D**-0.5), key=rand(B, H, *case["spatial"], D),
        value=rand(B, H, *case["spatial"], D),
        rpb=rand(H, *(2 * k - 1 for k in case["kernel"])) if case["bias"] else None,
        additional_keys=rand(B, H, n, D) if n else None, additional_values=rand(B, H, n, D) if n else None,
        attn=rand(B, H, *case["spatial"], K + n),
    )


def window_args(case: dict) -> tuple:
    return case["kernel"], case["dilation"], case["causal"]


def run_qk(case, t, backend):
    return QK[case["rank"]](t["query"], t["key"], case["kernel"], case["dilation"], t["additional_keys"],
                            case["causal"], t["rpb"], backend=backend)


def run_av(case, t, backend, attn=None):
    return AV[case["rank"]](t["attn"] if attn is None else attn, t["value"], case["kernel"], case["dilation"],
                            t["additional_values"], case["causal"], backend=backend)


def oracle_qk(case, t):
    return oracle.qk(t["query"], t["key"], *window_args(case), t["rpb"], t["additional_keys"])


def oracle_av(case, t, attn=None):
    return oracle.av(t["attn"] if attn is None else attn, t["value"], *window_args(case), t["additional_values"])


def assert_logits_close(got, want, tol):
    """The same -inf slots (masked by a causal window), the finite ones within ``tol`` (rel. error)."""
    masked = want.isneginf()
    assert torch.equal(got.isneginf(), masked)
    assert not got.isnan().any()
    if tol == 0:
        torch.testing.assert_close(got[~masked], want[~masked].to(got.dtype), rtol=1e-10, atol=1e-10)
    else:
        assert rel_err(got[~masked], want[~masked]) < tol


def leaves(t: dict, *names):
    return [t[n] for n in names if t[n] is not None]


SWEEP = [random_case(random.Random(i)) for i in range(64)]
TOLERANCE = {torch.float64: 0, torch.float32: 1e-5, torch.bfloat16: 1e-2}


# ---- values and gradients against the float64 transcription -------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", quick_first(SWEEP, 8), ids=case_id)
def test_qk_matches_natten_017_values_and_gradients(case, backend):
    dtype = torch.float64 if backend == "torch" else torch.float32
    t = make_inputs(case, dtype, seed=len(case_id(case)), requires_grad=True)
    got = run_qk(case, t, backend)
    assert got.shape == (*t["query"].shape[:-1], math.prod(case["kernel"]) + case["extra"]) and got.dtype == dtype
    want = oracle_qk(case, t)
    assert_logits_close(got, want, TOLERANCE[dtype])
    cotangent = torch.randn(want.shape, dtype=torch.float64).masked_fill(want.isneginf(), 0)
    inputs = leaves(t, "query", "key", "rpb", "additional_keys")
    mine = torch.autograd.grad(got, inputs, cotangent.to(dtype))
    theirs = torch.autograd.grad(want.masked_fill(want.isneginf(), 0), inputs, cotangent)
    for a, b in zip(mine, theirs):
        assert a.dtype == dtype and (rel_err(a, b) < 1e-10 if dtype == torch.float64 else rel_err(a, b) < 1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", quick_first(SWEEP[40:], 8), ids=case_id)
def test_av_matches_natten_017_values_and_gradients(case, backend):
    dtype = torch.float64 if backend == "torch" else torch.float32
    t = make_inputs(case, dtype, seed=len(case_id(case)) + 1, requires_grad=True)
    got = run_av(case, t, backend)
    assert got.shape == t["value"].shape and got.dtype == dtype
    want = oracle_av(case, t)
    assert rel_err(got, want) < (1e-12 if dtype == torch.float64 else 1e-5)
    cotangent = torch.randn(want.shape, dtype=torch.float64)
    inputs = leaves(t, "attn", "value", "additional_values")
    mine, theirs = torch.autograd.grad(got, inputs, cotangent.to(dtype)), torch.autograd.grad(want, inputs, cotangent)
    for a, b in zip(mine, theirs):
        assert a.dtype == dtype and rel_err(a, b) < (1e-12 if dtype == torch.float64 else 1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bf16_and_mixed_dtypes_as_natten_casts_them(backend):
    """bf16 maps with an fp32 bias (NATTEN casts rpb to key's dtype) and fp32 weights into a bf16 av
    (cast to value's dtype); gradients come back in each input's own dtype."""
    case = dict(rank=2, batch=2, heads=2, dim=16, spatial=(9, 10), kernel=(5, 3), dilation=(1, 2),
                causal=(False, False), bias=True, extra=2)
    t = make_inputs(case, torch.bfloat16, seed=5)
    t["rpb"] = t["rpb"].float().requires_grad_()
    t["query"].requires_grad_()
    logits = run_qk(case, t, backend)
    assert logits.dtype == torch.bfloat16
    assert rel_err(logits, oracle_qk(case, t)) < 1e-2
    assert torch.autograd.grad(logits.float().sum(), t["rpb"])[0].dtype == torch.float32
    weights = logits.float().softmax(-1).detach().requires_grad_()
    out = run_av(case, t, backend, attn=weights)
    assert out.dtype == torch.bfloat16 and rel_err(out, oracle_av(case, t, weights)) < 1e-2
    assert torch.autograd.grad(out.float().sum(), weights)[0].dtype == torch.float32


@pytest.mark.parametrize("backend", BACKENDS)
def test_causal_layout_masks_the_last_slots_near_the_origin_and_av_ignores_them(backend):
    """NATTEN 0.17's causal window starts at max(i - k + 1, 0): near the origin its first i + 1 slots are
    the keys and the rest are -inf; av skips those slots whatever weights they hold."""
    q, k = torch.randn(1, 1, 9, 4, dtype=torch.float64), torch.randn(1, 1, 9, 4, dtype=torch.float64)
    dtype = torch.float64 if backend == "torch" else torch.float32
    logits = surge_ops.na1d_qk(q.to(dtype), k.to(dtype), 5, is_causal=True, backend=backend)
    for i in range(9):
        keys = min(i + 1, 5)
        assert logits[0, 0, i, keys:].isneginf().all() and logits[0, 0, i, :keys].isfinite().all()
        first = max(i - 4, 0)
        torch.testing.assert_close(logits[0, 0, i, 0].double(), q[0, 0, i] @ k[0, 0, first], rtol=1e-6, atol=1e-6)
    garbage = torch.randn(1, 1, 9, 5, dtype=dtype).masked_fill(logits.isfinite(), 0.0)
    weights = logits.softmax(-1)
    v = torch.randn(1, 1, 9, 4, dtype=dtype)
    torch.testing.assert_close(surge_ops.na1d_av(weights + garbage, v, 5, is_causal=True, backend=backend),
                               surge_ops.na1d_av(weights, v, 5, is_causal=True, backend=backend))


def test_rpb_indexing_at_the_borders_by_hand():
    """2-D, k = 3: a corner query's window is the 3 x 3 block at the corner; its slot (a, b) holds key
    (a, b), at offset (a - 0, b - 0) from the query, bias index (a + 2, b + 2); the centre query's is the
    bias's centre 3 x 3 block."""
    H, spatial = 2, (5, 6)
    q = torch.zeros(1, H, *spatial, 4, dtype=torch.float64)
    rpb = torch.arange(H * 25, dtype=torch.float64).view(H, 5, 5)
    logits = surge_ops.na2d_qk(q, q, 3, rpb=rpb).view(1, H, *spatial, 3, 3)
    torch.testing.assert_close(logits[0, :, 0, 0], rpb[:, 2:, 2:])
    torch.testing.assert_close(logits[0, :, 2, 2], rpb[:, 1:4, 1:4])
    torch.testing.assert_close(logits[0, :, 4, 5], rpb[:, :3, :3])  # the far corner: keys before the query


# ---- a NAT-style block on the ops against dense attention with an explicit mask -------------------


def nat_block(x, qkv, proj, rpb, case, extra_kv=None, backend=None):
    """NATTEN 0.17's NeighborhoodAttention2D forward on the unfused path (natten/na2d.py): qkv Linear,
    heads first, q scaled, qk with rpb, softmax, av, proj."""
    B, X, Y, C = x.shape
    H = case["heads"]
    q, k, v = qkv(x).reshape(B, X, Y, 3, H, C // H).permute(3, 0, 4, 1, 2, 5)
    ak, av = (None, None) if extra_kv is None else extra_kv
    attn = surge_ops.na2d_qk(q * (C // H) ** -0.5, k, case["kernel"], case["dilation"], ak, case["causal"], rpb,
                             backend=backend).softmax(-1)
    out = surge_ops.na2d_av(attn, v, case["kernel"], case["dilation"], av, case["causal"], backend=backend)
    return proj(out.permute(0, 2, 3, 1, 4).reshape(B, X, Y, C))


def dense_block(x, qkv, proj, rpb, case, extra_kv=None):
    B, X, Y, C = x.shape
    H = case["heads"]
    q, k, v = qkv(x).reshape(B, X * Y, 3, H, C // H).permute(2, 0, 3, 1, 4)
    mask, bias = oracle.dense_mask_and_bias((X, Y), case["kernel"], case["dilation"], case["causal"], rpb)
    scores = (q * (C // H) ** -0.5) @ k.transpose(-1, -2) + bias
    scores = scores.masked_fill(~mask, float("-inf"))
    if extra_kv is not None:
        ak, av = extra_kv
        scores = torch.cat([scores, (q * (C // H) ** -0.5) @ ak.transpose(-1, -2)], -1)
        v = torch.cat([v, av.expand(B, H, -1, -1)], 2)
    out = scores.softmax(-1) @ v
    return proj(out.transpose(1, 2).reshape(B, X, Y, C))


BLOCKS = [
    dict(heads=2, kernel=(5, 5), dilation=(1, 1), causal=(False, False), bias=True, extra=0, spatial=(9, 11)),
    dict(heads=3, kernel=(3, 5), dilation=(2, 1), causal=(False, False), bias=True, extra=2, spatial=(8, 7)),
    dict(heads=2, kernel=(3, 3), dilation=(1, 2), causal=(True, False), bias=False, extra=1, spatial=(6, 9)),
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", quick_first(BLOCKS, 2))
def test_nat_block_matches_dense_attention_with_an_explicit_mask(case, backend):
    """Output and every gradient (input, qkv and proj weights, rpb, additional tokens) of a NAT block built
    on na2d_qk / na2d_av, against the same block as dense softmax attention with a mask and a dense bias."""
    dtype = torch.float64 if backend == "torch" else torch.float32
    torch.manual_seed(3)
    C, H = 8 * case["heads"], case["heads"]
    qkv, proj = torch.nn.Linear(C, 3 * C).to(dtype), torch.nn.Linear(C, C).to(dtype)
    x = torch.randn(2, *case["spatial"], C, dtype=dtype, requires_grad=True)
    rpb = None
    if case["bias"]:
        rpb = (0.5 * torch.randn(H, *(2 * k - 1 for k in case["kernel"]), dtype=dtype)).requires_grad_()
    n = case["extra"]
    extra = tuple(torch.randn(2, H, n, C // H, dtype=dtype, requires_grad=True) for _ in range(2)) if n else None
    params = [x, *qkv.parameters(), *proj.parameters(), *([rpb] if rpb is not None else []), *(extra or ())]
    got = nat_block(x, qkv, proj, rpb, case, extra, backend)
    cotangent = torch.randn_like(got)
    got_grads = torch.autograd.grad(got, params, cotangent)
    with torch.no_grad():
        qkv64, proj64 = (torch.nn.Linear(m.in_features, m.out_features).double() for m in (qkv, proj))
        for m64, m in ((qkv64, qkv), (proj64, proj)):
            m64.load_state_dict({k: v.double() for k, v in m.state_dict().items()})
    params64 = [p.detach().double().requires_grad_() for p in (x, *([rpb] if rpb is not None else []), *(extra or ()))]
    x64, rest = params64[0], params64[1:]
    rpb64 = rest.pop(0) if rpb is not None else None
    want = dense_block(x64, qkv64, proj64, rpb64, case, tuple(rest) or None)
    want_grads = torch.autograd.grad(
        want, [x64, *qkv64.parameters(), *proj64.parameters(), *params64[1:]], cotangent.double())
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    assert rel_err(got, want) < tol
    for a, b in zip(got_grads, want_grads):
        assert rel_err(a, b) < tol


# ---- the Triton kernels: every GPU tile, bounds-checked ---------------------------------------------


TILE_CASES = [
    # borders, dilation on one axis, a bias, additional tokens, a head dim no channel block divides
    dict(rank=2, batch=2, heads=1, dim=24, spatial=(7, 9), kernel=(5, 3), dilation=(1, 2), causal=(False, False),
         bias=True, extra=3),
    dict(rank=3, batch=1, heads=1, dim=8, spatial=(3, 7, 5), kernel=(3, 3, 3), dilation=(1, 2, 1),
         causal=(True, False, True), bias=False, extra=17),
    dict(rank=1, batch=1, heads=2, dim=8, spatial=(37,), kernel=(9,), dilation=(3,), causal=(False,), bias=True,
         extra=0),
]


def check_kernels(case, dtype=torch.float32):
    """qk and av forward and backward on the Triton backend against the float64 reference backend."""
    t64 = make_inputs(case, torch.float64, seed=9)
    t = {k: None if v is None else v.to(dtype).requires_grad_() for k, v in t64.items()}
    t64 = {k: None if v is None else v.requires_grad_() for k, v in t64.items()}
    for run, names in ((run_qk, ("query", "key", "rpb", "additional_keys")),
                       (run_av, ("attn", "value", "additional_values"))):
        got, want = run(case, t, "triton"), run(case, t64, "torch")
        assert_logits_close(got, want, 1e-5)
        cotangent = torch.randn(want.shape, dtype=torch.float64)
        grads = torch.autograd.grad(got, leaves(t, *names), cotangent.to(dtype))
        for a, b in zip(grads, torch.autograd.grad(want, leaves(t64, *names), cotangent)):
            assert rel_err(a, b) < 1e-5


@pytest.mark.skipif(not TRITON, reason="needs the triton backend")
@pytest.mark.parametrize("tiles", PARTS)
def test_every_gpu_tile_stays_in_bounds_and_matches_float64(tiles, monkeypatch):
    """Each tile the GPU may autotune to, and the fixed tiles of the two reductions, interpreted with every
    load and store checked against the kernel's tensor arguments."""
    if interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter")
    from surge_ops.na_unfused import triton_kernels as tk

    runs = [(dot_tile, sum_tile, case) for dot_tile, sum_tile in zip(tk.DOT_TILES, tk.SUM_TILES) for case in TILE_CASES]
    for dot_tile, sum_tile, case in part(runs, tiles):
        monkeypatch.setattr(tk.window_dot, "configs", [tk._config(dot_tile)])
        for kernel in (tk.window_sum, tk.inverse_sum):
            monkeypatch.setattr(kernel, "configs", [tk._config(sum_tile)])
        with bounds_checked():
            check_kernels(case)


@pytest.mark.skipif(not TRITON, reason="needs the triton backend")
def test_strided_views_and_an_empty_batch_on_the_kernels():
    """Heads-first views of a packed qkv (NAT's permute) and a batch of none."""
    packed = torch.randn(2, 7, 8, 3, 2, 16)
    q, k, v = packed.permute(3, 0, 4, 1, 2, 5)
    logits = surge_ops.na2d_qk(q, k, 3, backend="triton")
    torch.testing.assert_close(logits, surge_ops.na2d_qk(q.contiguous(), k.contiguous(), 3, backend="torch"))
    out = surge_ops.na2d_av(logits.softmax(-1), v, 3, backend="triton")
    torch.testing.assert_close(out, surge_ops.na2d_av(logits.softmax(-1), v.contiguous(), 3, backend="torch"))
    empty = torch.randn(0, 2, 7, 8, 16, requires_grad=True)
    logits = surge_ops.na2d_qk(empty, empty, 3, backend="triton")
    assert logits.shape == (0, 2, 7, 8, 9)
    assert torch.autograd.grad(logits.sum(), empty)[0].shape == empty.shape


# ---- the custom ops ---------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["torch", pytest.param("triton", marks=pytest.mark.slow)])
@pytest.mark.parametrize("rank", [1, 2, 3])
def test_opcheck_forward_and_backward(rank, backend):
    if backend == "triton" and not TRITON:
        pytest.skip("needs the triton backend")
    case = random_case(random.Random(200 + rank), rank)
    case.update(extra=2, bias=not any(case["causal"]), dim=8)
    t = make_inputs(case, torch.float32, seed=1)
    params = [list(x) for x in window_args(case)] + [backend]
    rpb = t["rpb"] if t["rpb"] is not None else t["query"].new_empty(0)
    qk = (t["query"], t["key"], rpb, t["additional_keys"])
    torch.library.opcheck(unfused_op.na_qk_forward, (*(x.clone().requires_grad_() for x in qk), *params))
    attn = unfused_op.na_qk_forward(*qk, *params)
    torch.library.opcheck(unfused_op.na_qk_backward, (torch.randn_like(attn), *qk, *params))
    av = (attn.masked_fill(attn.isinf(), 0).softmax(-1), t["value"], t["additional_values"])
    torch.library.opcheck(unfused_op.na_av_forward, (*(x.clone().requires_grad_() for x in av), *params))
    out = unfused_op.na_av_forward(*av, *params)
    torch.library.opcheck(unfused_op.na_av_backward, (torch.randn_like(out), *av, *params))


def test_eager_path_and_custom_ops_agree(monkeypatch):
    """Eager calls run the backend directly; the custom ops (torch.compile's path) give the same numbers."""
    case = dict(rank=2, batch=2, heads=2, dim=8, spatial=(7, 9), kernel=(3, 5), dilation=(2, 1),
                causal=(False, False), bias=True, extra=2)
    t = make_inputs(case, seed=4, requires_grad=True)
    calls = []
    real = unfused_op.QK.forward_op
    monkeypatch.setattr(unfused_op.QK, "forward_op", lambda *a: calls.append(a) or real(*a))

    def block():
        out = run_av(case, t, None, attn=run_qk(case, t, None).softmax(-1))
        return out, torch.autograd.grad(out.sum(), leaves(t, "query", "key", "rpb", "additional_keys", "value"))

    eager = block()
    assert calls == []
    monkeypatch.setattr(_dispatch, "_MODE_PROBES", None)
    through_ops = block()
    assert len(calls) == 1
    for a, b in zip((eager[0], *eager[1]), (through_ops[0], *through_ops[1])):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.slow
def test_torch_compile_fullgraph_nat_block():
    case = BLOCKS[1]
    C = 8 * case["heads"]
    qkv, proj = torch.nn.Linear(C, 3 * C), torch.nn.Linear(C, C)
    rpb = torch.randn(case["heads"], 5, 9, requires_grad=True)
    extra = tuple(torch.randn(2, case["heads"], 2, 8) for _ in range(2))
    x = torch.randn(2, *case["spatial"], C)
    compiled = torch.compile(lambda x: nat_block(x, qkv, proj, rpb, case, extra), fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(x), nat_block(x, qkv, proj, rpb, case, extra))
    compiled(x).sum().backward()
    assert rpb.grad is not None and rpb.grad.abs().sum() > 0


# ---- NATTEN 0.17.5's signatures, the older names, its checks ----------------------------------------

# From NATTEN v0.17.5 src/natten/functional.py (na3d_av's dilation has no default there).
SIGNATURES = {
    "na1d_qk": [("query",), ("key",), ("kernel_size",), ("dilation", 1), ("additional_keys", None),
                ("is_causal", False), ("rpb", None)],
    "na1d_av": [("attn",), ("value",), ("kernel_size",), ("dilation", 1), ("additional_values", None),
                ("is_causal", False)],
    "na3d_av": [("attn",), ("value",), ("kernel_size",), ("dilation",), ("additional_values", None),
                ("is_causal", False)],
}
SIGNATURES["na2d_qk"] = SIGNATURES["na3d_qk"] = SIGNATURES["na1d_qk"]
SIGNATURES["na2d_av"] = SIGNATURES["na1d_av"]
# From NATTEN v0.17.4 (the last to export them): the older names.
OLD_SIGNATURES = {
    "natten1dqkrpb": "query key rpb kernel_size dilation", "natten2dqkrpb": "query key rpb kernel_size dilation",
    "natten3dqkrpb": "query key rpb kernel_size_d kernel_size dilation_d dilation",
    "natten1dqk": "query key kernel_size dilation", "natten2dqk": "query key kernel_size dilation",
    "natten3dqk": "query key kernel_size_d kernel_size dilation_d dilation",
    "natten1dav": "attn value kernel_size dilation", "natten2dav": "attn value kernel_size dilation",
    "natten3dav": "attn value kernel_size_d kernel_size dilation_d dilation",
}


def test_signatures_are_natten_0175s_then_a_keyword_only_backend():
    for name, expected in SIGNATURES.items():
        params = list(inspect.signature(getattr(surge_ops, name)).parameters.values())
        assert params[-1].name == "backend" and params[-1].kind is inspect.Parameter.KEYWORD_ONLY
        got = [(p.name,) if p.default is inspect.Parameter.empty else (p.name, p.default) for p in params[:-1]]
        assert got == expected, name
        assert all(p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD for p in params[:-1])
    for name, expected in OLD_SIGNATURES.items():
        params = inspect.signature(getattr(surge_ops, name)).parameters.values()
        assert [p.name for p in params] == expected.split()
        assert all(p.default is inspect.Parameter.empty for p in params)


def test_older_names_are_the_ops_with_one_kernel_and_dilation_for_the_last_axes():
    t = make_inputs(dict(batch=1, heads=2, dim=8, spatial=(7, 7, 7), kernel=(3, 5, 5), bias=True, extra=0))
    q, k = t["query"], t["key"]
    rpb3 = t["rpb"]
    torch.testing.assert_close(surge_ops.natten3dqkrpb(q, k, rpb3, 3, 5, 2, 1),
                               surge_ops.na3d_qk(q, k, (3, 5, 5), (2, 1, 1), rpb=rpb3))
    torch.testing.assert_close(surge_ops.natten3dqk(q, k, 3, 5, 2, 1), surge_ops.na3d_qk(q, k, (3, 5, 5), (2, 1, 1)))
    a = surge_ops.natten3dqk(q, k, 3, 5, 1, 1).softmax(-1)
    torch.testing.assert_close(surge_ops.natten3dav(a, k, 3, 5, 1, 1), surge_ops.na3d_av(a, k, (3, 5, 5), 1))
    q2, rpb2 = q[..., 0, :], torch.randn(2, 5, 5, dtype=torch.float64)
    torch.testing.assert_close(surge_ops.natten2dqkrpb(q2, q2, rpb2, 3, 2), surge_ops.na2d_qk(q2, q2, 3, 2, rpb=rpb2))
    torch.testing.assert_close(surge_ops.natten2dqkrpb(q2, q2, None, 3, 2), surge_ops.natten2dqk(q2, q2, 3, 2))
    a2 = surge_ops.natten2dqk(q2, q2, 3, 2).softmax(-1)
    torch.testing.assert_close(surge_ops.natten2dav(a2, q2, 3, 2), surge_ops.na2d_av(a2, q2, 3, 2))
    q1, rpb1 = q[..., 0, 0, :], torch.randn(2, 5, dtype=torch.float64)
    torch.testing.assert_close(surge_ops.natten1dqkrpb(q1, q1, rpb1, 3, 1), surge_ops.na1d_qk(q1, q1, 3, rpb=rpb1))
    a1 = surge_ops.natten1dqk(q1, q1, 3, 2).softmax(-1)
    torch.testing.assert_close(surge_ops.natten1dav(a1, q1, 3, 2), surge_ops.na1d_av(a1, q1, 3, 2))


def _qk_call(**override):
    args = dict(query=torch.randn(1, 2, 6, 7, 8), key=torch.randn(1, 2, 6, 7, 8), kernel_size=3)
    args.update(override)
    return lambda: surge_ops.na2d_qk(**args)


def _av_call(**override):
    args = dict(attn=torch.randn(1, 2, 6, 7, 9), value=torch.randn(1, 2, 6, 7, 8), kernel_size=3)
    args.update(override)
    return lambda: surge_ops.na2d_av(**args)


REFUSALS = {
    "even-kernel": (_qk_call(kernel_size=4), ValueError, "kernel_size must be odd"),
    "kernel-1": (_av_call(kernel_size=(3, 1)), ValueError, "kernel_size must be odd and > 1"),
    "too-big": (_qk_call(kernel_size=3, dilation=(3, 1)), ValueError, "kernel_size * dilation must fit"),
    "rpb-causal": (_qk_call(rpb=torch.randn(2, 5, 5), is_causal=(True, False)), NotImplementedError,
                   "rpb is not defined"),
    "rpb-shape": (_qk_call(rpb=torch.randn(2, 5, 3)), ValueError, "rpb must be [heads, 2 * kernel_size - 1"),
    "key-shape": (_qk_call(key=torch.randn(1, 2, 6, 7, 4)), ValueError, "key must have query's shape"),
    "heads-last-rank": (_qk_call(query=torch.randn(1, 6, 7, 8)), ValueError, "query must be [batch, heads, X, Y"),
    "extra-keys": (_qk_call(additional_keys=torch.randn(1, 3, 2, 8)), ValueError,
                   "additional_keys must be [batch, heads"),
    "weights": (_av_call(attn=torch.randn(1, 2, 6, 7, 10)), ValueError, "attn must have 9 weights per query"),
    "weights-with-extra": (_av_call(additional_values=torch.randn(1, 2, 2, 8)), ValueError,
                           "attn must have 11 weights per query"),
    "value-dtype": (_av_call(additional_values=torch.randn(1, 2, 0, 8, dtype=torch.float64)), TypeError,
                    "additional_values must have value's dtype"),
    "causal-not-bool": (_av_call(is_causal=1), TypeError, "is_causal must be a bool"),
}


@pytest.mark.parametrize("name", REFUSALS)
def test_natten_017s_checks_name_the_argument(name):
    call, error, message = REFUSALS[name]
    with pytest.raises(error, match=message.replace("[", r"\[").replace("*", r"\*")):
        call()


def test_rpb_with_causal_is_also_a_value_error():
    with pytest.raises(ValueError):
        _qk_call(rpb=torch.randn(2, 5, 5), is_causal=True)()


def test_none_dilation_and_causal_and_lists_are_nattens_defaults():
    q = torch.randn(1, 1, 6, 7, 4, dtype=torch.float64)
    torch.testing.assert_close(surge_ops.na2d_qk(q, q, [3, 5], None, None, None), surge_ops.na2d_qk(q, q, (3, 5)))


# ---- dispatch -----------------------------------------------------------------------------------


def test_backends_lists_the_six_ops_with_reasons():
    listed = surge_ops.backends()
    for op in ("na1d_qk", "na1d_av", "na2d_qk", "na2d_av", "na3d_qk", "na3d_av"):
        assert list(listed[op]) == ["cuda", "triton", "torch"]
        assert "Triton kernels run it on a GPU" in listed[op]["cuda"]
        assert listed[op]["torch"] is None


@pytest.mark.skipif(not TRITON, reason="needs the triton backend")
def test_triton_refuses_float64_and_automatic_selection_skips_the_interpreter():
    q = torch.randn(1, 1, 5, 5, 4, dtype=torch.float64)
    d = unfused_op.DISPATCHERS["qk", 2]
    args = (q, q, q.new_empty(0), q.new_empty(1, 1, 0, 4), unfused_op.check_window(3, 1, False, (5, 5)))
    assert "float64" in d.explain(*args)["triton"]
    with pytest.warns(RuntimeWarning, match="falling back to 'torch'"):
        surge_ops.na2d_qk(q, q, 3, backend="triton")
    if interpreter_builder() is not None:
        assert d.select(None, *(a.float() if isinstance(a, torch.Tensor) else a for a in args)).name == "torch"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        surge_ops.na2d_qk(q.float(), q.float(), 3, backend="triton")
