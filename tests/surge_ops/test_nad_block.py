"""nad_block: every backend against the released block's module chain in float64 (LayerNorm modules,
RoPE tables, the na2d reference: nothing of the op's own code), forward and backward; the Triton
kernel (CPU interpreter here, bounds-checked, poisoned output) at odd shapes and with every GPU tile;
autocast, what a training step keeps, dispatch, custom op, torch.compile, errors."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import surge_ops
from surge_ops.nad_block import triton as block_triton
from surge_ops.nad_block.op import dispatcher, nad_block_forward
from surge_ops.nad_block.reference import NADBlockWeights
from surge_ops.qknorm_rope.rope import apply_rope, rope_tables, neighborhood_temperature
from .kernel_checks import TOLERANCE, poisoned_allocations, rel_err, relu_kink_clearance
from .triton_bounds import bounds_checked, interpreter_builder
from ..torch_flags import untraceable_autocast_probe

BACKENDS = ["torch", "split", "triton"]


def backend_device(backend: str) -> str:
    reason = surge_ops.backends()["nad_block"][backend]
    if reason is not None:
        pytest.skip(f"nad_block backend {backend!r} unavailable: {reason}")
    return "cuda" if torch.cuda.is_available() else "cpu"


@pytest.fixture(autouse=True)
def poisoned_output():
    with poisoned_allocations():
        yield


class ReleasedBlock(nn.Module):
    """The released NAD block as modules: qkv Linear, LayerNorm(q), LayerNorm(k), RoPE, na2d, proj,
    residual, ReLU MLP, residual."""

    def __init__(self, C: int, heads: int, kernel_size, dilation=1, hidden: int | None = None):
        super().__init__()
        self.heads, self.kernel_size, self.dilation = heads, kernel_size, dilation
        D = C // heads
        self.qkv, self.proj = nn.Linear(C, 3 * C), nn.Linear(C, C)
        self.q_norm, self.k_norm = nn.LayerNorm(D, eps=1e-6), nn.LayerNorm(D, eps=1e-6)
        self.fc1, self.fc2 = nn.Linear(C, hidden or 4 * C), nn.Linear(hidden or 4 * C, C)
        with torch.no_grad():  # parameters away from their init, so that each one matters
            for p in self.parameters():
                p.add_(0.1 * torch.randn_like(p))

    def forward(self, x):
        B, X, Y, C = x.shape
        q, k, v = self.qkv(x).reshape(B, X, Y, 3, self.heads, C // self.heads).unbind(3)
        q, k = self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype)
        nb = (self.kernel_size,) * 2 if isinstance(self.kernel_size, int) else self.kernel_size
        dil = (self.dilation,) * 2 if isinstance(self.dilation, int) else self.dilation
        sin, cos = rope_tables(X, Y, C // self.heads, neighborhood_temperature(nb, dil), x.device)
        q, k = apply_rope(q, sin, cos), apply_rope(k, sin, cos)
        a = surge_ops.na2d(q, k, v, self.kernel_size, dilation=self.dilation, backend="torch").reshape(B, X, Y, C)
        y = x + self.proj(a)
        return y + self.fc2(F.relu(self.fc1(y)))

    def clear_the_relu_kink(self, x, margin: float = 0.02) -> "ReleasedBlock":
        """fc1's biases shifted so that no pre-activation of x lies within ``margin`` of 0 in float64
        (kernel_checks.relu_kink_clearance): 16-bit gradients then cannot differ by flipped units."""
        with torch.no_grad():
            exact = float64_chain(self)
            captured = []
            hook = exact.fc1.register_forward_hook(lambda m, args, out: captured.append(out))
            exact(x.double())
            hook.remove()
            self.fc1.bias += relu_kink_clearance(captured[0].reshape(-1, self.fc1.out_features), margin).to(self.fc1.bias.dtype)
        return self

    def weights(self) -> NADBlockWeights:
        return NADBlockWeights(self.qkv.weight, self.qkv.bias, self.q_norm.weight, self.q_norm.bias,
                               self.k_norm.weight, self.k_norm.bias, self.proj.weight, self.proj.bias,
                               self.fc1.weight, self.fc1.bias, self.fc2.weight, self.fc2.bias)

    def call(self, x, backend, weights=None):
        return surge_ops.nad_block(x, weights or self.weights(), heads=self.heads, kernel_size=self.kernel_size,
                                   dilation=self.dilation, backend=backend)


def make_case(case, dtype=torch.float32, device="cpu"):
    B, X, Y, C, heads, kernel_size, dilation = case
    block = ReleasedBlock(C, heads, kernel_size, dilation).to(device)
    x = torch.randn(B, X, Y, C, device=device, dtype=dtype)
    return block, x


def float64_chain(block: ReleasedBlock) -> ReleasedBlock:
    exact = ReleasedBlock(block.qkv.in_features, block.heads, block.kernel_size, block.dilation,
                          block.fc1.out_features).to(block.qkv.weight.device).double()
    exact.load_state_dict(block.state_dict())
    return exact


CASES = {
    # name: (B, X, Y, C, heads, kernel_size, dilation); the interpreter's query tile is 4 x 8
    "small": (1, 5, 6, 32, 2, 3, 1),
    "map-smaller-than-a-tile": (2, 3, 5, 32, 1, 3, 1),
    "kernel-bigger-than-a-tile": pytest.param((1, 10, 12, 32, 2, 9, 1), marks=pytest.mark.slow),
    "odd-map-batch": pytest.param((2, 11, 13, 32, 2, 5, 1), marks=pytest.mark.slow),
    "dilated-non-square-kernel": pytest.param((1, 9, 10, 32, 1, (3, 5), (2, 1)), marks=pytest.mark.slow),
    "head-dim-16": pytest.param((1, 7, 9, 64, 4, 5, 1), marks=pytest.mark.slow),
    "width-128": pytest.param((1, 6, 7, 128, 2, 3, 1), marks=pytest.mark.slow),
    "width-256": pytest.param((1, 5, 6, 256, 4, 3, 1), marks=pytest.mark.slow),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("case", CASES.values(), ids=CASES.keys())
@pytest.mark.parametrize("backend", BACKENDS)
def test_forward_matches_the_released_chain_in_float64(backend, case, dtype):
    device = backend_device(backend)
    block, x = make_case(case, dtype, device)
    weights = NADBlockWeights(*(w.detach().to(dtype) for w in block.weights()))
    with torch.no_grad():
        got = block.call(x, backend, weights)
        want = float64_chain(block)(x.double())
        chain = block.to(dtype)(x)
    assert got.shape == x.shape and got.dtype == dtype
    assert rel_err(got, want) < TOLERANCE[dtype]
    # the roundings of the chain: in bf16 its error against float64 is the chain's, not double it
    assert rel_err(got, want) < 1.5 * rel_err(chain, want) + 1e-6


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradients_match_the_released_chain_in_float64(backend):
    """The backward recomputes the block from x: every gradient (x and the 12 weights) against
    autograd of the float64 chain."""
    device = backend_device(backend)
    block, x = make_case((2, 5, 7, 32, 2, 3, 1), torch.float32, device)
    x = x.requires_grad_()
    params = list(block.weights())
    grad_out = torch.randn_like(x)
    got = torch.autograd.grad(block.call(x, backend), [x, *params], grad_out)
    exact = float64_chain(block)
    x64 = x.detach().double().requires_grad_()
    want = torch.autograd.grad(exact(x64), [x64, *exact.weights()], grad_out.double())
    for name, g, w, p in zip(["x", *NADBlockWeights._fields], got, want, [x, *params]):
        assert g.dtype == p.dtype, name
        assert rel_err(g, w) < TOLERANCE[torch.float32], (name, rel_err(g, w))


def test_a_training_step_keeps_only_the_block_input():
    """What autograd saves for the backward: x and the weights, nothing the block computes."""
    block, x = make_case(CASES["small"])
    inputs = {t.untyped_storage().data_ptr() for t in (x, *block.weights())}
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
        block.call(x.requires_grad_(), "split").sum()
    assert saved and all(t.untyped_storage().data_ptr() in inputs for t in saved)
    saved.clear()
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
        block(x)  # the module chain keeps its activations
    assert sum(t.numel() for t in saved if t.untyped_storage().data_ptr() not in inputs) > 10 * x.numel()


def test_the_backward_reruns_the_attention_but_not_the_tail(monkeypatch):
    """The backward recomputes qkv and the attention core, whose outputs the tail's backward needs; the
    tail's forward is not rerun (its backward recomputes what it needs from attn and x)."""
    from surge_ops.proj_residual_mlp.op import dispatcher as tail_dispatcher
    from surge_ops.qknorm_rope.op import dispatcher as core_dispatcher

    calls = []
    for name, dispatcher in (("core", core_dispatcher), ("tail", tail_dispatcher)):
        backend = dispatcher.get("torch")
        for method in ("forward", "backward"):
            original = getattr(backend, method)

            def counted(*args, _original=original, _what=f"{name} {method}"):
                calls.append(_what)
                return _original(*args)

            monkeypatch.setattr(backend, method, counted)
    block, x = make_case(CASES["small"])
    out = block.call(x.requires_grad_(), "split")
    assert calls == ["core forward", "tail forward"]
    calls.clear()
    out.backward(torch.randn_like(out))
    assert calls == ["core forward", "tail backward", "core backward"]


def test_the_backward_on_the_tma_core_keeps_its_rerun_normalised_q_and_k(monkeypatch):
    """With the TMA main loop as the core (what a capture takes on Hopper), the backward's rerun keeps
    the normalised, rotated q and k for the core's backward: two LayerNorm + RoPE row passes over q
    and k a block (not four; each pass is one launch for both), and every gradient still matches the
    float64 chain."""
    from surge_ops.nad_block.backends import Split, SplitBackend
    from surge_ops.qknorm_rope import triton as core_triton

    if surge_ops.backends()["na2d_qknorm_rope"]["triton-tma"] is not None or interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter")
    row_passes = []
    original = core_triton._normalise_rows
    monkeypatch.setattr(core_triton, "_normalise_rows", lambda *a: row_passes.append(1) or original(*a))
    monkeypatch.setitem(dispatcher._backends, "split", SplitBackend(Split(core="triton-tma", tail="torch")))
    block, x = make_case((2, 5, 7, 32, 2, 3, 1))
    x = x.requires_grad_()
    params = list(block.weights())
    grad_out = torch.randn_like(x)
    out = block.call(x, "split")
    assert len(row_passes) == 1  # the forward's
    got = torch.autograd.grad(out, [x, *params], grad_out)
    assert len(row_passes) == 2  # and the rerun's, kept for the core's backward
    exact = float64_chain(block)
    x64 = x.detach().double().requires_grad_()
    want = torch.autograd.grad(exact(x64), [x64, *exact.weights()], grad_out.double())
    for name, g, w in zip(["x", *NADBlockWeights._fields], got, want):
        assert rel_err(g, w) < TOLERANCE[torch.float32], (name, rel_err(g, w))


@pytest.mark.parametrize("backend", ["torch", "split"])
def test_autocast_matches_the_module_chain(backend):
    """bf16 autocast with fp32 x and parameters: Linear operands in bf16, the fp32 stream stays fp32,
    and the fp32 gradients are as close to float64 as the chain's own (bf16-rounded matmul gradients
    make both up to a few % off; no ReLU unit lies near its kink)."""
    device = backend_device(backend)
    block, x = make_case((2, 6, 5, 32, 2, 3, 1), torch.float32, device)
    got, chain = autocast_gradients_against_float64(block, x, backend)
    assert got.dtype == chain.dtype == torch.float32
    assert rel_err(got, chain) < 5e-3


def autocast_gradients_against_float64(block: ReleasedBlock, x, backend: str):
    """Runs the block on ``backend`` and as the module chain under bf16 autocast, and checks every
    gradient (x and the 12 weights) against the float64 chain: at most twice the module chain's own
    error, plus 1e-3 (fc1's units moved off their ReLU kink first). Returns both outputs."""
    block.clear_the_relu_kink(x)
    x = x.requires_grad_()
    params = list(block.weights())
    with torch.autocast(x.device.type, dtype=torch.bfloat16):
        chain, got = block(x), block.call(x, backend)
    grad_out = torch.randn_like(chain)
    exact = float64_chain(block)
    x64 = x.detach().double().requires_grad_()
    want = torch.autograd.grad(exact(x64), [x64, *exact.weights()], grad_out.double())
    for name, g, c, w in zip(["x", *NADBlockWeights._fields], torch.autograd.grad(got, [x, *params], grad_out),
                             torch.autograd.grad(chain, [x, *params], grad_out), want):
        assert g.dtype == c.dtype, name
        assert rel_err(g, w) < 2 * rel_err(c, w) + 1e-3, (name, rel_err(g, w), rel_err(c, w))
    return got.detach(), chain.detach()


def test_triton_under_autocast_matches_the_module_chain():
    backend_device("triton")
    block, x = make_case(CASES["small"])
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        chain, got = block(x), block.call(x, "triton")
    assert got.dtype == torch.float32 and rel_err(got, chain) < 5e-3


def triton_kernels():
    import importlib

    return importlib.import_module("surge_ops.nad_block.triton_kernels")


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("case", [(1, 17, 9, 64, 1, 9, 1), (2, 10, 19, 128, 2, 5, 1)], ids=["stage-5", "stage-4"])
def test_triton_with_every_gpu_tile_stays_in_bounds_and_matches_float64(case, dtype, monkeypatch):
    """Each tile the GPU may autotune to, interpreted with every load and store checked against the
    kernel's tensor arguments: an index past a tensor fails here before it is an illegal address on a
    GPU. The maps are not multiples of any tile, and k = 9 exceeds the 8-row tile."""
    if surge_ops.backends()["nad_block"]["triton"] is not None or interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter (the GPU runs these tiles under -m cuda)")
    tk = triton_kernels()
    block, x = make_case(case, dtype)
    weights = NADBlockWeights(*(w.detach() for w in block.weights()))
    with torch.no_grad():
        want = float64_chain(block)(x.double())
    tiles = tk.gpu_configs(case[3], 4 * case[3])
    assert len(tiles) > 1
    for tile in tiles:
        monkeypatch.setattr(tk.nad_block_fwd, "configs", [tile])
        with bounds_checked(), torch.no_grad():
            got = block.call(x, "triton", weights)
        assert rel_err(got, want) < TOLERANCE[dtype], tile
    for kv_tile in tk.kv_gpu_configs():  # and each row-kernel tile that writes the keys and values it reads
        monkeypatch.setattr(tk.nad_block_kv, "configs", [kv_tile])
        with bounds_checked(), torch.no_grad():
            got = block.call(x, "triton", weights)
        assert rel_err(got, want) < TOLERANCE[dtype], kv_tile


@pytest.mark.parametrize("C, hidden", [(16, 64), (32, 128), (64, 256), (128, 512), (256, 1024)])
def test_gpu_autotune_space_only_offers_tiles_that_fit(C, hidden):
    if surge_ops.backends()["nad_block"]["triton"] is not None:
        pytest.skip("triton unavailable")
    tk = triton_kernels()
    kept = tk.gpu_configs(C, hidden)
    assert kept
    for config in kept:
        assert hidden % config.kwargs["BLOCK_H"] == 0
        assert config.kwargs["TX"] * config.kwargs["TY"] * C <= tk.MAX_ACCUMULATOR


def test_empty_batch_gives_an_empty_output():
    block, x = make_case(CASES["small"])
    for backend in BACKENDS:
        if surge_ops.backends()["nad_block"][backend] is None:
            out = block.call(x[:0], backend)
            assert out.shape == (0, *x.shape[1:])


@pytest.mark.parametrize("backend", ["torch", "split"])
def test_custom_op_passes_opcheck(backend):
    block, x = make_case((1, 4, 5, 16, 1, 3, 1))
    args = (x.requires_grad_(), *(w.detach().requires_grad_() for w in block.weights()))
    torch.library.opcheck(nad_block_forward, (*args, 1, [3, 3], [1, 1], 1e-6, True, 0.25, torch.float32, backend))


def test_compiled_block_matches_eager():
    """fullgraph=True: no graph break around the custom op (aot_eager on the CPU)."""
    block, x = make_case((1, 6, 5, 32, 2, 3, 1))

    def run(x):
        return block.call(x, "split") * 2

    torch._dynamo.reset()
    compiled = torch.compile(run, fullgraph=True, backend="aot_eager")
    leaf = x.requires_grad_()
    want, got = run(leaf), compiled(leaf)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    grad_out = torch.randn_like(want)
    torch.testing.assert_close(torch.autograd.grad(got, leaf, grad_out)[0], torch.autograd.grad(want, leaf, grad_out)[0],
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("autocast", [False, True], ids=["fp32", "bf16-autocast"])
def test_compiled_block_asks_nothing_that_breaks_the_graph(autocast, monkeypatch):
    """The op's own Python (checks, autocast dtype, backend choice) traces into one graph even where
    torch.compile cannot trace ``torch.amp.is_autocast_available`` (torch 2.11: a graph break at every
    NAD block, which split the compiled decoder into a frame per block)."""
    block, x = make_case((1, 6, 5, 32, 2, 3, 1))
    want = block.call(x, "split")
    untraceable_autocast_probe(monkeypatch)

    def run(x):
        return block.call(x, "split")

    torch._dynamo.reset()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast, cache_enabled=False):
        got = torch.compile(run, fullgraph=True, backend="aot_eager")(x)
        eager = run(x)
    assert got.dtype == eager.dtype
    torch.testing.assert_close(got, eager, rtol=0, atol=0)
    if not autocast:
        torch.testing.assert_close(got, want, rtol=0, atol=0)


@pytest.mark.cuda
@pytest.mark.parametrize("C, dtype, want", [
    (64, torch.bfloat16, "triton"), (64, torch.float16, "triton"), (128, torch.bfloat16, "split"),
    (64, torch.float32, "split"),
], ids=["64-bf16", "64-fp16", "128-bf16", "64-fp32"])
def test_gpu_auto_selection_takes_the_one_kernel_block_only_where_it_measured_faster(C, dtype, want):
    backend_device("triton")
    block, x = make_case((1, 12, 12, C, C // 32, 9, 1), device="cuda")
    cfg = config_of(block, x)._replace(compute_dtype=dtype)
    assert dispatcher.select(None, x.to(dtype), block.weights(), cfg).name == want
    if want == "split":
        assert "measured faster" in block_triton.BACKEND.auto_refusal(x, block.weights(), cfg)


def test_cpu_auto_selection_runs_the_split_ops():
    block, x = make_case(CASES["small"])
    assert dispatcher.select(None, x, block.weights(), config_of(block, x)).name == "split"


def config_of(block, x):
    from surge_ops._checks import neighborhood
    from surge_ops.nad_block.reference import BlockConfig

    nb = neighborhood(block.kernel_size, block.dilation, False, x.shape[1:3])
    return BlockConfig(block.heads, nb, 1e-6, True, (x.shape[-1] // block.heads) ** -0.5, x.dtype)


def test_triton_says_where_it_does_not_run_and_why():
    block, x = make_case((1, 5, 6, 32, 2, 3, 1))
    assert "interpreter" in block_triton.BACKEND.auto_refusal(x, block.weights(), config_of(block, x))
    block, x = make_case((1, 5, 6, 48, 1, 3, 1))
    assert "width 48" in block_triton.BACKEND.unsupported(x, block.weights(), config_of(block, x))
    block, x = make_case((1, 5, 6, 32, 4, 3, 1))
    assert "head_dim 8" in block_triton.BACKEND.unsupported(x, block.weights(), config_of(block, x))
    block, x = make_case((1, 5, 6, 256, 1, 3, 1))  # one fp32 head of 256: 512 KiB of k and v weights
    reason = block_triton.BACKEND.unsupported(x, block.weights(), config_of(block, x))
    assert "512 KiB" in reason and "head_dim 256" in reason
    bf16 = config_of(block, x)._replace(compute_dtype=torch.bfloat16)
    assert "256 KiB" in block_triton.BACKEND.unsupported(x.bfloat16(), block.weights(), bf16)
    assert block_triton.BACKEND.unsupported(x.bfloat16(), block.weights(), bf16._replace(heads=2)) is None  # 128 KiB


@pytest.mark.parametrize("name, shape, match", [
    ("qkv_weight", (96, 16), r"qkv_weight must have shape \(96, 32\)"),
    ("q_norm_bias", (32,), r"q_norm_bias must have shape \(16,\)"),
    ("fc2_weight", (128, 32), r"fc2_weight must have shape \(32, 128\)"),
])
def test_wrong_weight_shapes_name_the_argument(name, shape, match):
    block, x = make_case(CASES["small"])
    with pytest.raises(ValueError, match=match):
        block.call(x, "torch", block.weights()._replace(**{name: torch.zeros(shape)}))


def test_other_bad_inputs_name_the_argument():
    block, x = make_case(CASES["small"])
    w = block.weights()
    call = lambda x=x, w=w, **kw: surge_ops.nad_block(x, w, **{"heads": 2, "kernel_size": 3, **kw})  # noqa: E731
    with pytest.raises(ValueError, match="x must be"):
        call(x[0])
    with pytest.raises(TypeError, match="x must be a floating-point tensor"):
        call(x.long())
    with pytest.raises(ValueError, match="x must have a width C divisible by heads = 3, got C = 32"):
        call(heads=3)
    with pytest.raises(ValueError, match="heads must be an int >= 1, got 0"):
        call(heads=0)
    with pytest.raises(ValueError, match="eps must be a finite number > 0, got -1.0"):
        call(eps=-1.0)
    with pytest.raises(ValueError, match="eps must be a finite number > 0, got nan"):
        call(eps=float("nan"))
    with pytest.raises(ValueError, match="scale must be"):
        call(scale=float("nan"))
    with pytest.raises(TypeError, match="rope must be a bool"):
        call(rope="no")
    with pytest.raises(TypeError, match="weights must be a NADBlockWeights"):
        call(w=list(w)[:5])
    with pytest.raises(ValueError, match=r"kernel_size \* dilation must fit the map's axis 0 of length 5"):
        call(kernel_size=7)
    with pytest.raises(ValueError, match="unknown backend='cudnn'"):
        call(backend="cudnn")


def test_is_listed():
    assert set(surge_ops.backends()["nad_block"]) == {"triton", "triton-tma", "split", "torch"}


POLICIES = {"bf16": (torch.bfloat16, False), "tf32": (torch.float32, True), "fp32": (torch.float32, False)}
# (side, C, policy): every policy where the block is memory-bound, and the compute-bound 128^2 stage in
# bf16 (each row autotunes its own kernels)
STAGE_CASES = [(512, 64, "bf16"), (512, 64, "tf32"), (512, 64, "fp32"), (256, 128, "bf16"), (256, 128, "tf32"),
               (128, 256, "bf16")]


@pytest.mark.cuda
@pytest.mark.parametrize("side, C, policy", STAGE_CASES, ids=["-".join(map(str, c)) for c in STAGE_CASES])
def test_triton_at_the_nad_stage_shapes(side, C, policy):
    """The stages the fused block runs at in a 512 x 512 NAD (batch 1), forward against the float64
    chain (the backward, which runs the split ops' kernels: the next test)."""
    from .kernel_checks import TF32_TOLERANCE, matmul_tf32

    backend_device("triton")
    dtype, tf32 = POLICIES[policy]
    torch.manual_seed(side + C)
    block, x = make_case((1, side, side, C, C // 64, 9, 1), dtype, "cuda")
    weights = NADBlockWeights(*(w.detach().to(dtype) for w in block.weights()))
    with matmul_tf32(tf32), torch.no_grad():
        got = block.call(x, "triton", weights)
    with torch.no_grad():
        want = float64_chain(block)(x.double())
    assert rel_err(got, want) < (TF32_TOLERANCE if tf32 else TOLERANCE[dtype])


@pytest.mark.cuda
@pytest.mark.parametrize("side, C", [(512, 64), (256, 128), (128, 256)], ids=["512-64", "256-128", "128-256"])
def test_backward_at_the_nad_stage_shapes_under_autocast(side, C):
    """A training step's fused blocks at the stages of a 512 x 512 NAD: bf16 autocast, fp32 x and
    parameters; every gradient (the bias gradients as one GEMM row each: ``column_sums``) as close to
    float64 as the module chain's own."""
    backend_device("split")
    torch.manual_seed(side + C)
    block, x = make_case((1, side, side, C, C // 64, 9, 1), torch.float32, "cuda")
    autocast_gradients_against_float64(block, x, "split")


# The triton-tma backend: the block kernel with the key/value halo fetched in TMA bands (dilation 1).
TMA_CASES = {name: CASES[name] for name in ("small", "map-smaller-than-a-tile")}
TMA_SLOW_CASES = {"kernel-bigger-than-a-tile": (1, 10, 12, 32, 2, 9, 1), "odd-map-batch": (2, 11, 13, 32, 2, 5, 1),
                  "head-dim-16": (1, 7, 9, 64, 4, 5, 1), "width-128": (1, 6, 7, 128, 2, 3, 1)}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("case", [*TMA_CASES.values(), *(pytest.param(c, marks=pytest.mark.slow)
                                                         for c in TMA_SLOW_CASES.values())],
                         ids=[*TMA_CASES, *TMA_SLOW_CASES])
def test_triton_tma_matches_the_released_chain_in_float64(case, dtype):
    device = backend_device("triton-tma")
    if device == "cuda" and torch.cuda.get_device_capability()[0] < 9:
        pytest.skip("the TMA main loop needs a Hopper GPU")
    block, x = make_case(case, dtype, device)
    weights = NADBlockWeights(*(w.detach().to(dtype) for w in block.weights()))
    with torch.no_grad():
        got = block.call(x, "triton-tma", weights)
        want = float64_chain(block)(x.double())
    assert got.shape == x.shape and got.dtype == dtype
    assert rel_err(got, want) < TOLERANCE[dtype]


@pytest.mark.slow
def test_triton_tma_with_every_gpu_tile_stays_in_bounds_and_matches_float64(monkeypatch):
    if surge_ops.backends()["nad_block"]["triton-tma"] is not None or interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter (the GPU runs these tiles under -m cuda)")
    tk = triton_kernels()
    block, x = make_case((1, 17, 9, 64, 1, 9, 1))
    weights = NADBlockWeights(*(w.detach() for w in block.weights()))
    with torch.no_grad():
        want = float64_chain(block)(x.double())
    tiles = tk.gpu_configs(64, 256)
    for tile in tiles:
        monkeypatch.setattr(tk.nad_block_fwd, "configs", [tile])
        with bounds_checked(), torch.no_grad():
            got = block.call(x, "triton-tma", weights)
        assert rel_err(got, want) < TOLERANCE[torch.float32], tile


def test_triton_tma_refuses_dilation_and_is_chosen_automatically_only_for_captured_work():
    from surge_ops.na2d.triton_tma import HOST_TIME

    block, x = make_case(CASES["small"])
    backend = dispatcher.get("triton-tma")
    dilated = config_of(block, x)._replace(nb=config_of(block, x).nb._replace(dilation=(2, 1)))
    if backend.unavailable() is None:
        assert "dilation" in backend.unsupported(x, block.weights(), dilated)
    assert dispatcher.select(None, x, block.weights(), config_of(block, x)).name != "triton-tma"
    if torch.cuda.is_available() and backend.unavailable() is None:  # eager: its host time refuses it
        cfg = config_of(block, x.cuda())._replace(compute_dtype=torch.bfloat16)
        assert dispatcher.explain(x.cuda().bfloat16(), block.weights(), cfg)["triton-tma"] == HOST_TIME


@pytest.mark.cuda
@pytest.mark.parametrize("side, C, policy", [(512, 64, "bf16"), (512, 64, "tf32"), (256, 128, "bf16")],
                         ids=["512-64-bf16", "512-64-tf32", "256-128-bf16"])
def test_triton_tma_at_the_nad_stage_shapes(side, C, policy):
    from .kernel_checks import TF32_TOLERANCE, matmul_tf32

    backend_device("triton-tma")
    if torch.cuda.get_device_capability()[0] < 9:
        pytest.skip("the TMA main loop needs a Hopper GPU")
    dtype, tf32 = POLICIES[policy]
    block, x = make_case((1, side, side, C, C // 64, 9, 1), dtype, "cuda")
    weights = NADBlockWeights(*(w.detach().to(dtype) for w in block.weights()))
    with matmul_tf32(tf32), torch.no_grad():
        got = block.call(x, "triton-tma", weights)
    with torch.no_grad():
        want = float64_chain(block)(x.double())
    assert rel_err(got, want) < (TF32_TOLERANCE if tf32 else TOLERANCE[dtype])
