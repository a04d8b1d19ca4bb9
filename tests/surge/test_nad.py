"""NAD: parameter names and outputs of the released implementation, fused vs unfused attention."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from surge.models import nad as nad_module
from surge.models.nad import NAD, NADExecution
from ..torch_flags import untraceable_autocast_probe

KEYS_FILE = Path(__file__).parent / "data" / "released_nad_keys.txt"
RELEASED_CONFIG = dict(dim_in=[1026, 2, 2, 2, 2], dim_out=[None, None, None, None, 3])


def tiny_nad_kwargs(**overrides) -> dict:
    kwargs = dict(dim_in=[12, 2, 2], dim_out=[None, 5, 3], embed_dim=[16, 8, 8], depth=[2, 1, 1], head_dim=4, kernel_size=3)
    return {**kwargs, **overrides}


def random_features(batch: int, rows: int, cols: int, dim_in) -> list[torch.Tensor | None]:
    return [None if d is None else torch.randn(batch, d, rows * 2**level, cols * 2**level) for level, d in enumerate(dim_in)]


def randomize_(module: torch.nn.Module) -> None:
    """Non-default values everywhere (LayerNorm affine included), so a swapped parameter shows."""
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0, 0.3)


def released_nad_class():
    """The authors' NAD from a checkout named by SURGE_RELEASED_SRC (its repo root or nad.py), or None."""
    source = os.environ.get("SURGE_RELEASED_SRC")
    if not source:
        return None, "set SURGE_RELEASED_SRC to a checkout of karimknaebel/surge to compare against the released NAD"
    path = Path(source)
    if path.is_dir():
        path = path / "src" / "surge" / "modules" / "heads" / "nad.py"
    if not path.is_file():
        return None, f"SURGE_RELEASED_SRC={source}: no nad.py at {path}"
    spec = importlib.util.spec_from_file_location("released_surge_nad", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ImportError as error:  # it needs timm, natten and specbuild
        return None, f"the released NAD cannot be imported here: {error}"
    return module.NAD, None


def read_released_keys() -> dict[str, tuple[int, ...]]:
    keys = {}
    for line in KEYS_FILE.read_text().splitlines():
        if line and not line.startswith("#"):
            name, shape = line.split()
            keys[name] = tuple(int(s) for s in shape.split("x"))
    return keys


def test_state_dict_matches_released_key_list():
    with torch.device("meta"):
        ours = NAD(**RELEASED_CONFIG)
    ours_keys = {k: tuple(v.shape) for k, v in ours.state_dict().items()}
    released = read_released_keys()
    assert len(released) == 208
    assert list(ours_keys) == list(released)  # same names, same order
    assert ours_keys == released


def test_released_nad_gives_the_same_output():
    released_cls, reason = released_nad_class()
    if released_cls is None:
        pytest.skip(reason)
    # Three stages keep the maps small: the released code runs natten, slow on the CPU.
    kwargs = dict(dim_in=[20, 2, 2], dim_out=[None, 4, 3], embed_dim=[32, 16, 16], depth=2, head_dim=8, kernel_size=5)
    theirs = released_cls(**kwargs).eval()
    randomize_(theirs)
    ours = NAD(**kwargs).eval()
    ours.load_state_dict(theirs.state_dict(), strict=True)
    for fused in (True, False):
        ours.set_attention(fused=fused)
        for rows, cols in ((6, 9), (8, 5)):  # two resolutions, landscape and portrait
            features = random_features(2, rows, cols, kwargs["dim_in"])
            with torch.no_grad():
                expected, actual = theirs(features), ours(features)
            assert expected[0] is None and actual[0] is None
            for e, a in zip(expected[1:], actual[1:]):
                assert a.shape == e.shape
                error = ((a - e).abs().max() / e.abs().max()).item()
                print(f"released vs ours (fused={fused}, grid {rows}x{cols}, out {tuple(a.shape)}): max rel error {error:.2e}")
                torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-5 * e.abs().max().item())


@pytest.mark.parametrize("shape", [(2, 5, 7), (1, 4, 4)])
def test_fused_and_unfused_attention_agree_forward_and_backward(shape):
    batch, rows, cols = shape
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch").double()
    randomize_(model)
    features = [f.double().requires_grad_(f is not None) if f is not None else None
                for f in random_features(batch, rows, cols, [12, 2, 2])]

    def run(fused: bool):
        model.set_attention(fused=fused, backend="torch")
        model.zero_grad()
        outputs = model(features)
        weights = [torch.randn_like(o) for o in outputs if o is not None]
        loss = sum((o * w).sum() for o, w in zip([o for o in outputs if o is not None], weights))
        grads = torch.autograd.grad(loss, [*model.parameters(), features[0]])
        return [o for o in outputs if o is not None], grads

    torch.manual_seed(1)
    fused_out, fused_grads = run(True)
    torch.manual_seed(1)
    unfused_out, unfused_grads = run(False)
    for a, b in zip(fused_out, unfused_out):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    for a, b in zip(fused_grads, unfused_grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_fused_and_unfused_agree_in_float32():
    model = NAD(**tiny_nad_kwargs())
    randomize_(model)
    features = random_features(2, 5, 6, [12, 2, 2])
    outputs = {}
    for fused in (True, False):
        model.set_attention(fused=fused, backend="torch")
        with torch.no_grad():
            outputs[fused] = model(features)[-1]
    torch.testing.assert_close(outputs[True], outputs[False], rtol=1e-5, atol=1e-5 * outputs[False].abs().max().item())


def test_attention_path_follows_the_flag(monkeypatch):
    calls = {"fused": 0, "na2d": 0}
    real_fused, real_na2d = nad_module.surge_ops.na2d_qknorm_rope, nad_module.surge_ops.na2d

    def counting(name, fn):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            assert kwargs["backend"] == "torch"
            return fn(*args, **kwargs)
        return wrapper

    monkeypatch.setattr(nad_module.surge_ops, "na2d_qknorm_rope", counting("fused", real_fused))
    monkeypatch.setattr(nad_module.surge_ops, "na2d", counting("na2d", real_na2d))
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch")
    features = random_features(1, 4, 4, [12, 2, 2])
    with torch.no_grad():
        model(features)
        assert calls == {"fused": 4, "na2d": 0}
        model.set_attention(fused=False, backend="torch")
        model(features)
        assert calls == {"fused": 4, "na2d": 4}
        # Without QK LayerNorm the fused op does not apply: the unfused path runs whatever the flag.
        plain = NAD(**tiny_nad_kwargs(qk_norm=False), attention_backend="torch")
        plain(features)
        assert calls["na2d"] == 8


def test_automatic_backend_runs():
    model = NAD(**tiny_nad_kwargs())
    assert all(m.backend is None and m.fused for m in model.attention_modules())
    with torch.no_grad():
        out = model(random_features(1, 4, 5, [12, 2, 2]))
    assert out[0] is None and out[1].shape == (1, 5, 8, 10) and out[2].shape == (1, 3, 16, 20)
    assert torch.isfinite(out[2]).all()


def test_channels_last_forward_equals_nchw_forward():
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch")
    features = random_features(2, 4, 6, [12, 2, 2])
    with torch.no_grad():
        nchw = model(features)
        channels_last = model.forward_channels_last([None if f is None else f.permute(0, 2, 3, 1) for f in features])
    for a, b in zip(nchw, channels_last):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b.permute(0, 3, 1, 2), rtol=0, atol=0)


def test_leading_batch_dims_are_kept():
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch")
    features = [f.unflatten(0, (2, 3)) for f in random_features(6, 4, 4, [12, 2, 2])]
    with torch.no_grad():
        out = model(features)
    assert out[2].shape == (2, 3, 3, 16, 16)


def test_structure_matches_the_paper():
    with torch.device("meta"):
        model = NAD(**RELEASED_CONFIG)
    assert [len(s.blocks) for s in model.stages] == [3] * 5
    attn = model.stages[0].blocks[0].attn
    assert (attn.num_heads, attn.head_dim, attn.kernel_size) == (16, 64, (9, 9))
    assert math.isclose(model.stages[0].rope_temperature, 9 / math.pi)
    assert isinstance(model.stages[0].blocks[0].norm1, torch.nn.Identity)
    assert model.stages[0].blocks[0].mlp[0].out_features == 4096
    assert [s.upsample.resample.out_channels for s in model.stages[:4]] == [512, 256, 128, 64]
    assert model.stages[4].upsample is None


def test_transposed_conv_taps_start_equal():
    model = NAD(**tiny_nad_kwargs())
    weight = model.stages[0].upsample.resample.weight
    assert torch.equal(weight, weight[:, :, :1, :1].expand_as(weight))


def test_bad_arguments_name_the_argument():
    with pytest.raises(ValueError, match="depth"):
        NAD(**tiny_nad_kwargs(depth=[1, 1]))
    with pytest.raises(ValueError, match="head_dim"):
        NAD(**tiny_nad_kwargs(head_dim=6))
    with pytest.raises(ValueError, match="upsample_mode must be one of"):
        NAD(**tiny_nad_kwargs(upsample_mode="cubic"))


def test_block_tail_is_off_by_default_and_follows_the_flag(monkeypatch):
    calls = []
    real = nad_module.surge_ops.proj_residual_mlp
    monkeypatch.setattr(nad_module.surge_ops, "proj_residual_mlp",
                        lambda *args, **kwargs: calls.append(kwargs["backend"]) or real(*args, **kwargs))
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch")
    features = random_features(1, 4, 4, [12, 2, 2])
    with torch.no_grad():
        model(features)
        assert calls == []
        model.set_block_tail(fused=True, backend="torch")
        model(features)
        assert calls == ["torch"] * 4  # one per block
        NAD(**tiny_nad_kwargs(), fused_block_tail=True)(features)
        assert calls == ["torch"] * 4 + [None] * 4
        # LayerScale or another activation: the blocks keep the module chain
        for overrides in (dict(init_values=0.5), dict(act_layer="gelu")):
            other = NAD(**tiny_nad_kwargs(**overrides), attention_backend="torch").set_block_tail(fused=True)
            other(features)
            assert calls == ["torch"] * 4 + [None] * 4, overrides


FUSED_PATHS = {  # name: (constructor arguments, how the fused run switches the path on)
    "tail-after-fused-attention": (dict(fused_attention=True), lambda m: m.set_block_tail(fused=True, backend="torch")),
    "tail-after-unfused-attention": (dict(fused_attention=False), lambda m: m.set_block_tail(fused=True, backend="torch")),
    "block-split": (dict(), lambda m: m.set_fused_block(fused=True, backend="split")),
    "block-torch": (dict(), lambda m: m.set_fused_block(fused=True, backend="torch")),
}


@pytest.mark.parametrize("path", FUSED_PATHS)
def test_fused_paths_equal_the_module_chain(path):
    """Forward and every gradient (a training step's), float64, so any difference is a wiring error."""
    options, switch_on = FUSED_PATHS[path]
    features = [f.double().requires_grad_() if f is not None else None for f in random_features(2, 5, 3, [12, 2, 2])]

    def run(fused: bool):
        torch.manual_seed(0)
        model = NAD(**tiny_nad_kwargs(), attention_backend="torch", **options).double()
        randomize_(model)
        model = switch_on(model) if fused else model.set_fused_block(fused=False)
        outputs = [o for o in model(features) if o is not None]
        loss = sum((o * torch.cos(torch.arange(o.numel(), dtype=o.dtype).view_as(o))).sum() for o in outputs)
        return outputs, torch.autograd.grad(loss, [*model.parameters(), features[0]])

    (fused_out, fused_grads), (chain_out, chain_grads) = run(True), run(False)
    for a, b in zip([*fused_out, *fused_grads], [*chain_out, *chain_grads]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_triton_block_tail_in_a_nad():
    """The Triton kernel (CPU interpreter here) at the block widths it supports, against the chain."""
    import surge_ops

    if surge_ops.backends()["proj_residual_mlp"]["triton"] is not None:
        pytest.skip(surge_ops.backends()["proj_residual_mlp"]["triton"])
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model = NAD(**tiny_nad_kwargs(embed_dim=[32, 16, 16], head_dim=8), attention_backend="torch").to(device)
    randomize_(model)
    features = [f.to(device) if f is not None else None for f in random_features(1, 3, 5, [12, 2, 2])]
    with torch.no_grad():
        chain = model(features)[-1]
        fused = model.set_block_tail(fused=True, backend="triton")(features)[-1]
    torch.testing.assert_close(fused, chain, rtol=1e-4, atol=1e-4 * chain.abs().max().item())


@pytest.mark.slow
def test_block_with_fused_attention_and_tail_compiles_without_graph_breaks(monkeypatch):
    from surge.models.nad import NADBlock

    untraceable_autocast_probe(monkeypatch)

    block = NADBlock(32, num_heads=2, qk_norm=True, kernel_size=5, rope_temperature=5 / math.pi).eval()
    block.set_execution(NADExecution(attention_backend="torch", fused_tail=True, tail_backend="torch"))
    randomize_(block)
    x = torch.randn(2, 7, 6, 32)
    torch._dynamo.reset()
    compiled = torch.compile(block, fullgraph=True, backend="aot_eager")
    with torch.no_grad():
        torch.testing.assert_close(compiled(x), block(x), rtol=1e-5, atol=1e-5)


def activation_storage_reuse(model: torch.nn.Module, inputs, activation_type=torch.nn.ReLU) -> list[bool]:
    """For every ReLU of ``model``, whether its output reuses its input's storage in an inference pass."""
    reused = []
    hooks = [m.register_forward_hook(lambda _, args, out: reused.append(out.data_ptr() == args[0].data_ptr()))
             for m in model.modules() if type(m) is activation_type]
    try:
        with torch.no_grad():
            model(inputs)
    finally:
        for hook in hooks:
            hook.remove()
    return reused


def test_mlp_relu_writes_over_the_hidden_instead_of_a_second_copy():
    """The MLP's hidden is the forward's largest tensor at the last stage; an in-place ReLU keeps one
    of it alive instead of two (eager peak memory); autograd still accepts it."""
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch")
    inputs = random_features(1, 4, 5, tiny_nad_kwargs()["dim_in"])
    reused = activation_storage_reuse(model, inputs)
    assert reused and all(reused)
    # autograd accepts it: nothing saved for the backward is overwritten
    out = model([None if f is None else f.requires_grad_() for f in inputs])
    sum(o.square().sum() for o in out if o is not None).backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)


@pytest.mark.slow
@pytest.mark.parametrize("decoder", ["nad", "convstack-l"])
def test_grad_checkpointing_recomputes_blocks_and_changes_no_number(decoder):
    """With set_grad_checkpointing every block runs again in the backward (its activations were not
    kept), outputs and gradients stay bit-identical, and inference runs each block once."""
    from surge.models.convstack import ConvStackL, ResidualConvBlock
    from surge.models.nad import NADBlock

    kwargs = tiny_nad_kwargs()
    torch.manual_seed(0)
    if decoder == "nad":
        model, block_type = NAD(**kwargs, attention_backend="torch"), NADBlock
    else:
        model, block_type = ConvStackL(**{k: kwargs[k] for k in ("dim_in", "dim_out", "embed_dim", "depth")}), ResidualConvBlock
    randomize_(model)
    inputs = random_features(2, 4, 5, kwargs["dim_in"])
    calls = []

    def counted(forward):  # counted inside forward: the recomputation fires no forward hooks (torch 2.13)
        def run(*args):
            calls.append(1)
            return forward(*args)
        return run

    for module in model.modules():
        if isinstance(module, block_type):
            module.forward = counted(module.forward)
    blocks = sum(isinstance(m, block_type) for m in model.modules())

    def step():
        calls.clear()
        model.zero_grad()
        features = [None if f is None else f.clone().requires_grad_() for f in inputs]
        outs = model(features)
        sum(o.square().sum() for o in outs if o is not None).backward()
        return [o.detach() for o in outs if o is not None], [p.grad for p in model.parameters()], len(calls)

    plain_outs, plain_grads, plain_calls = step()
    assert model.set_grad_checkpointing() is model
    outs, grads, checkpointed_calls = step()
    assert (plain_calls, checkpointed_calls) == (blocks, 2 * blocks)
    assert all(torch.equal(a, b) for a, b in zip(outs, plain_outs))
    assert all(torch.equal(a, b) for a, b in zip(grads, plain_grads))
    calls.clear()
    with torch.no_grad():
        model(inputs)
    assert len(calls) == blocks
    model.set_grad_checkpointing(False)
    assert step()[2] == blocks


@pytest.mark.parametrize("decoder", ["nad", "convstack-l"])
def test_a_stage_drops_its_projected_feature_before_its_blocks_run(decoder):
    """Once a stage has added its projected input feature to the running features, nothing holds the
    feature while the blocks run: one activation less at the eager inference peak."""
    import weakref

    from surge.models.convstack import ConvStackL

    kwargs = tiny_nad_kwargs()
    if decoder == "nad":
        model = NAD(**kwargs, attention_backend="torch")
    else:
        model = ConvStackL(**{k: kwargs[k] for k in ("dim_in", "dim_out", "embed_dim", "depth")})
    stage = model.stages[1]  # a stage with a running input: x + projected feature is a new tensor
    projected, alive_in_blocks = [], []
    stage.input_projection.register_forward_hook(lambda m, a, out: projected.append(weakref.ref(out)))
    stage.blocks[0].register_forward_pre_hook(lambda m, a: alive_in_blocks.append(projected[-1]() is not None))
    with torch.no_grad():
        model(random_features(1, 4, 5, kwargs["dim_in"]))
    assert alive_in_blocks == [False]


def test_fused_block_is_the_default_on_a_gpu_and_opt_in_on_the_cpu(monkeypatch):
    calls = []
    real = nad_module.surge_ops.nad_block
    monkeypatch.setattr(nad_module.surge_ops, "nad_block",
                        lambda *args, **kwargs: calls.append(kwargs["backend"]) or real(*args, **kwargs))
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch")
    assert all(block.fused_block and block.can_fuse_block for block in model.blocks())
    features = random_features(1, 4, 4, [12, 2, 2])
    with torch.no_grad():
        model(features)  # CPU tensors: the per-op path
        assert calls == []
        model.set_fused_block(backend="split")(features)
        assert calls == ["split"] * 4  # one per block
        model.set_fused_block(fused=False, backend="split")(features)
        assert calls == ["split"] * 4
        # LayerScale or another activation: the blocks keep the module chain
        for overrides in (dict(init_values=0.5), dict(act_layer="gelu"), dict(qk_norm=False)):
            NAD(**tiny_nad_kwargs(**overrides), attention_backend="torch").set_fused_block(backend="split")(features)
            assert calls == ["split"] * 4, overrides


def test_triton_fused_block_in_a_nad():
    """The one-kernel block (CPU interpreter here) in a NAD, against the per-op path."""
    import surge_ops

    if surge_ops.backends()["nad_block"]["triton"] is not None:
        pytest.skip(surge_ops.backends()["nad_block"]["triton"])
    model = NAD(**tiny_nad_kwargs(embed_dim=[32, 16, 16], head_dim=16, depth=1), attention_backend="torch")
    randomize_(model)
    features = random_features(1, 3, 5, [12, 2, 2])
    with torch.no_grad():
        chain = model.set_fused_block(fused=False)(features)[-1]
        fused = model.set_fused_block(fused=True, backend="triton")(features)[-1]
    torch.testing.assert_close(fused, chain, rtol=1e-4, atol=1e-4 * chain.abs().max().item())


def test_fused_block_compiles_without_graph_breaks(monkeypatch):
    from surge.models.nad import NADBlock

    untraceable_autocast_probe(monkeypatch)

    block = NADBlock(32, num_heads=2, qk_norm=True, kernel_size=5, rope_temperature=5 / math.pi)
    block.set_fused_block(True, "split")
    randomize_(block)
    x = torch.randn(2, 7, 6, 32, requires_grad=True)
    torch._dynamo.reset()
    compiled = torch.compile(block, fullgraph=True, backend="aot_eager")
    want, got = block(x), compiled(x)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    grad = torch.randn_like(want)
    for g, w in zip(torch.autograd.grad(got, [x, *block.parameters()], grad),
                    torch.autograd.grad(want, [x, *block.parameters()], grad)):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-5)


def test_fused_block_max_width_picks_which_blocks_run_fused(monkeypatch):
    """``set_fused_block(max_width=...)``: blocks up to that width run as one nad_block call, wider
    ones the per-op path, and the decoder computes the same either way."""
    import surge_ops

    model = NAD(**tiny_nad_kwargs(embed_dim=[16, 8, 8]), attention_backend="torch")
    randomize_(model)
    features = random_features(1, 3, 5, [12, 2, 2])
    widths = []
    real = surge_ops.nad_block
    monkeypatch.setattr(surge_ops, "nad_block", lambda x, *args, **kwargs: widths.append(x.shape[-1]) or real(x, *args, **kwargs))
    with torch.no_grad():
        chain = model.set_fused_block(fused=False)(features)[-1]
        for max_width, fused_widths in ((8, [8, 8]), (16, [16, 16, 8, 8]), (7, [])):
            widths.clear()
            out = model.set_fused_block(fused=True, backend="torch", max_width=max_width)(features)[-1]
            assert widths == fused_widths
            torch.testing.assert_close(out, chain, rtol=1e-5, atol=1e-5 * chain.abs().max().item())
    with pytest.raises(ValueError, match="max_width must be an int >= 1"):
        model.set_fused_block(max_width=0)


def test_one_frozen_execution_setting_reaches_every_block_and_attention_module():
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch", fused_block_tail=True)
    assert model.execution == NADExecution(attention_backend="torch", fused_tail=True)
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.execution.fused_block = False
    wanted = NADExecution(fused_block=False, block_backend="split", block_max_width=256, fused_attention=False,
                          attention_backend="torch", fused_tail=True, tail_backend="torch")
    assert model.set_execution(wanted) is model and model.execution is wanted
    assert all(b.execution is wanted and b.attn.execution is wanted for b in model.blocks())
    changed = dataclasses.replace(model.execution, attention_backend=None)
    model.set_execution(changed)
    assert all(m.backend is None and not m.fused for m in model.attention_modules())
    with pytest.raises(TypeError, match="execution must be a NADExecution"):
        model.set_execution({"fused_block": False})
    with pytest.raises(TypeError, match="fused_tail must be a bool"):
        NADExecution(fused_tail=1)
    with pytest.raises(ValueError, match="block_max_width must be an int >= 1"):
        NADExecution(block_max_width=0)


def test_set_wrappers_leave_the_fields_they_are_not_given():
    """None means "leave as is": a width set after a backend keeps the backend (it dropped it once), and
    the same for the attention's and the block tail's backends."""
    model = NAD(**tiny_nad_kwargs())
    model.set_fused_block(backend="triton").set_fused_block(max_width=256)
    assert (model.execution.block_backend, model.execution.block_max_width) == ("triton", 256)
    model.set_fused_block(fused=False)
    assert (model.execution.fused_block, model.execution.block_backend) == (False, "triton")
    model.set_attention(backend="torch").set_attention(fused=False)
    assert (model.execution.fused_attention, model.execution.attention_backend) == (False, "torch")
    model.set_block_tail(backend="torch").set_block_tail(fused=True)
    assert (model.execution.fused_tail, model.execution.tail_backend) == (True, "torch")
    block = model.blocks()[0]
    block.set_fused_block(True, "split").set_fused_block(max_width=64)
    assert (block.execution.fused_block, block.execution.block_backend, block.fused_block_max_width) == (
        True, "split", 64)


def test_rope_tables_are_built_only_where_the_unfused_attention_reads_them(monkeypatch):
    built = []
    real = nad_module.rope_tables
    monkeypatch.setattr(nad_module, "rope_tables", lambda *args: built.append(args) or real(*args))
    model = NAD(**tiny_nad_kwargs(), attention_backend="torch")
    features = random_features(1, 3, 4, [12, 2, 2])
    with torch.no_grad():
        model(features)  # fused attention
        assert built == []
        model.set_attention(fused=False)(features)
        assert len(built) == 3  # one pair per stage
        built.clear()
        model.set_fused_block(backend="split")(features)  # every block one nad_block call
        assert built == []


def test_natten_torch_compile_reaches_the_unfused_attention_for_16_bit_calls_only(monkeypatch):
    seen = []
    real = nad_module.surge_ops.na2d
    monkeypatch.setattr(nad_module.surge_ops, "na2d",
                        lambda *args, **kwargs: seen.append((args[0].dtype, kwargs["torch_compile"])) or real(*args, **kwargs))
    model = NAD(**tiny_nad_kwargs(depth=1), fused_attention=False, attention_backend="torch")
    features = random_features(1, 3, 4, [12, 2, 2])
    with torch.no_grad():
        model(features)
        model.set_execution(dataclasses.replace(model.execution, natten_torch_compile=True))(features)
        model.bfloat16()([f.bfloat16() if f is not None else None for f in features])
    assert seen == [(torch.float32, False)] * 3 + [(torch.float32, False)] * 3 + [(torch.bfloat16, True)] * 3


def test_fusion_checks_follow_each_condition_and_later_module_edits():
    """``can_fuse_tail`` / ``can_fuse_block`` (read from the module dicts on every forward) against
    each condition of the released block, including submodules and biases replaced after building."""
    from surge.models.nad import DEFAULT_ROPE_TEMPERATURE_SCALE, NADBlock, effective_rope_temperature

    released = effective_rope_temperature(3, 1, DEFAULT_ROPE_TEMPERATURE_SCALE)

    def block(**kwargs):
        return NADBlock(16, num_heads=2, qk_norm=True, kernel_size=3, rope_temperature=released, **kwargs)

    assert block().can_fuse_tail and block().can_fuse_block
    assert not block(norm_layer="layer_norm").can_fuse_tail
    assert not block(init_values=0.1).can_fuse_tail
    assert not block(act_layer="gelu").can_fuse_tail
    no_qkv_bias = block(qkv_bias=False)
    assert no_qkv_bias.can_fuse_tail and not no_qkv_bias.can_fuse_block
    dropout = block(proj_drop=0.1)
    assert not dropout.train().can_fuse_tail and dropout.eval().can_fuse_tail
    edited = block()
    edited.mlp[1] = nn.GELU()
    assert not edited.can_fuse_tail
    edited = block()
    edited.mlp[2].bias = None
    assert not edited.can_fuse_tail and not edited.can_fuse_block
    edited = block()
    edited.attn.rope_temperature = released + 1.0  # not the temperature the fused op implements
    assert edited.can_fuse_tail and not edited.can_fuse_block
    edited = block()
    edited.norm2 = nn.LayerNorm(16)
    assert not edited.can_fuse_block and not edited.runs_fused_block(torch.zeros(1, 3, 3, 16))


@pytest.mark.parametrize("autocast", [False, True], ids=["fp32", "bf16-autocast"])
def test_the_per_op_mlp_runs_linear_relu_at_inference_and_the_modules_under_a_hook(autocast, monkeypatch):
    """The per-op blocks' fc1 + ReLU as one op at inference: the decoder's output bit for bit the
    modules' (a forward hook on fc1 makes the block call them, and the hook sees every call)."""
    fused_ops = []
    real = torch._addmm_activation
    monkeypatch.setattr(torch, "_addmm_activation", lambda *a, **k: fused_ops.append(1) or real(*a, **k))
    model = NAD(**tiny_nad_kwargs(embed_dim=[16, 8, 8]), attention_backend="torch")
    randomize_(model)
    features = random_features(2, 3, 5, [12, 2, 2])
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        fused = model(features)[-1]
        assert len(fused_ops) == len(model.blocks())
        seen = []
        handles = [block.mlp[0].register_forward_hook(lambda m, a, out: seen.append(out.shape))
                   for block in model.blocks()]
        chain = model(features)[-1]
        for handle in handles:
            handle.remove()
    assert len(seen) == len(model.blocks()) and len(fused_ops) == len(model.blocks())  # none more under hooks
    torch.testing.assert_close(fused, chain, rtol=0, atol=0)
