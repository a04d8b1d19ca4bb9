"""CapturedStep: a whole training step replayed from a CUDA graph equals the same steps run eagerly.

On a CPU the eager contract is checked (static buffers refilled each call, gradients zeroed by the
step, not accumulated); on a GPU the graph itself, with the NAD decoder's fused blocks in bf16 and
fp32 (our CUDA and Triton backward kernels replayed), against an eager copy of the same model.
"""

from __future__ import annotations

import copy
import dataclasses
import pathlib
import subprocess
import sys

import pytest
import torch
from torch import nn

from surge.models.nad import NAD
from surge.train.captured_step import CapturedStep
from surge.train.config import TRAINING_BLOCK_MAX_WIDTH
from surge.validation import InvalidType, InvalidValue


def _mlp() -> nn.Module:
    return nn.Sequential(nn.Linear(6, 16), nn.GELU(), nn.Linear(16, 3))


def _step_fn(model: nn.Module, optimizer: torch.optim.Optimizer):
    def step(x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        loss = (model(x) - target).square().mean()
        loss.backward()
        optimizer.step()
        return loss.detach()

    return step


def _plain_step(model, optimizer, x, target):
    optimizer.zero_grad(set_to_none=True)
    return _step_fn(model, optimizer)(x, target)


def test_on_a_cpu_each_call_is_one_eager_step_on_its_own_inputs():
    torch.manual_seed(0)
    model = _mlp()
    twin = copy.deepcopy(model)
    optimizer, twin_optimizer = (torch.optim.AdamW(m.parameters(), lr=1e-2) for m in (model, twin))
    batches = [(torch.randn(5, 6), torch.randn(5, 3)) for _ in range(4)]
    step = CapturedStep(_step_fn(model, optimizer), batches[0], optimizer)
    assert step.graph is None and not step.captured  # a CPU: the eager contract, no warm-up steps
    for x, target in batches:
        loss = step(x, target)
        want = _plain_step(twin, twin_optimizer, x, target)
        torch.testing.assert_close(loss, want, rtol=0, atol=0)
        for p, q in zip(model.parameters(), twin.parameters()):
            torch.testing.assert_close(p, q, rtol=0, atol=0)  # same ops in the same order: bit for bit


def test_the_static_inputs_are_copies_refilled_each_call():
    torch.manual_seed(0)
    model = _mlp()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.0)
    x, target = torch.randn(5, 6), torch.randn(5, 3)
    step = CapturedStep(_step_fn(model, optimizer), [x, target], optimizer)
    first = step(x, target)
    x_before = x.clone()
    x.fill_(float("nan"))  # the caller's tensor changed after the call: the step holds its own copy
    assert torch.equal(step.static_inputs[0], x_before)
    new_x = torch.randn(5, 6)
    second = step(new_x, target)
    assert torch.equal(step.static_inputs[0], new_x) and not torch.equal(first, second)


def test_state_tensors_cover_parameters_and_optimizer_state():
    model = _mlp()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    step = CapturedStep(_step_fn(model, optimizer), [torch.randn(2, 6), torch.randn(2, 3)], optimizer)
    step(torch.randn(2, 6), torch.randn(2, 3))
    state = step.state_tensors()
    ids = {id(t) for t in state}
    assert all(id(p) in ids for p in model.parameters())
    assert len(state) == 4 + 3 * 4  # 4 parameters; AdamW's step, exp_avg, exp_avg_sq for each


def test_bad_arguments_name_the_argument():
    model = _mlp()
    optimizer = torch.optim.AdamW(model.parameters())
    inputs = [torch.randn(2, 6), torch.randn(2, 3)]
    with pytest.raises(InvalidType, match="^step must be callable"):
        CapturedStep(None, inputs, optimizer)
    with pytest.raises(InvalidType, match="^optimizer must be a torch.optim.Optimizer"):
        CapturedStep(_step_fn(model, optimizer), inputs, "adamw")
    with pytest.raises(InvalidType, match="^inputs must be a non-empty sequence of tensors"):
        CapturedStep(_step_fn(model, optimizer), [], optimizer)
    with pytest.raises(InvalidValue, match="^warmup must be an int >= 1"):
        CapturedStep(_step_fn(model, optimizer), inputs, optimizer, warmup=0)
    with pytest.raises(InvalidType, match="^capture must be a bool"):
        CapturedStep(_step_fn(model, optimizer), inputs, optimizer, capture="yes")
    step = CapturedStep(_step_fn(model, optimizer), inputs, optimizer)
    with pytest.raises(InvalidValue, match=r"^inputs\[0\] must have the shape \(2, 6\) and dtype torch.float32"):
        step(torch.randn(3, 6), inputs[1])
    with pytest.raises(InvalidValue, match=r"^inputs\[1\] must have the shape \(2, 3\) and dtype torch.float32"):
        step(inputs[0], inputs[1].double())
    with pytest.raises(TypeError, match="made for 2 inputs, got 1"):
        step(inputs[0])


# ---------------------------------------------------------------------------------------------- GPU


@pytest.mark.cuda
def test_an_optimizer_that_cannot_be_captured_is_refused_before_any_step():
    model = _mlp().cuda()
    optimizer = torch.optim.AdamW(model.parameters(), capturable=False)
    before = [p.detach().clone() for p in model.parameters()]
    with pytest.raises(InvalidValue, match="^optimizer must be made with capturable=True"):
        CapturedStep(_step_fn(model, optimizer), [torch.randn(2, 6, device="cuda"), torch.randn(2, 3, device="cuda")],
                     optimizer)
    assert all(torch.equal(p, b) for p, b in zip(model.parameters(), before))  # no warm-up step ran


SYNCING_STEP = """
import torch
from torch import nn
from surge.train.captured_step import CapturedStep

model = nn.Linear(6, 3).cuda()
optimizer = torch.optim.AdamW(model.parameters(), capturable=True)

def syncing(x, target):
    loss = (model(x) - target).square().mean()
    if loss.item() > 0:  # a host sync: not capturable
        loss.backward()
    optimizer.step()
    return loss.detach()

try:
    CapturedStep(syncing, [torch.randn(2, 6, device="cuda"), torch.randn(2, 3, device="cuda")], optimizer)
except RuntimeError as error:
    print("refused:", error)
"""


@pytest.mark.cuda
def test_a_step_that_syncs_with_the_host_cannot_be_captured():
    # its own process: a failed capture leaves torch's CUDA random generator unusable in the process
    done = subprocess.run([sys.executable, "-c", SYNCING_STEP], capture_output=True, text=True, timeout=120,
                          cwd=pathlib.Path(__file__).resolve().parents[2])
    assert done.returncode == 0, done.stderr[-2000:]
    assert "refused: the training step could not be captured into a CUDA graph" in done.stdout, done.stdout


def _gpu_nad(width_blocks: bool) -> nn.Module:
    # head_dim 32 and widths 64 / 32: shapes the CUDA and Triton kernels take (the tiny test NAD's head_dim 4 is the
    # torch reference's); sides not multiples of the tiles
    model = NAD(dim_in=[64 + 2, 2, 2], dim_out=[None, None, 3], embed_dim=[64, 64, 32], depth=[2, 1, 1], head_dim=32,
                kernel_size=7).cuda()
    if width_blocks:
        model.set_execution(dataclasses.replace(model.execution, block_max_width=TRAINING_BLOCK_MAX_WIDTH))
    return model


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.bfloat16, None], ids=["bf16", "fp32"])
def test_captured_nad_steps_equal_eager_steps(dtype):
    torch.manual_seed(0)
    eager_model = _gpu_nad(width_blocks=True)
    captured_model = copy.deepcopy(eager_model)
    rows, cols = 11, 13

    def batch():
        features = [torch.randn(1, 66, rows, cols, device="cuda"),
                    torch.randn(1, 2, 2 * rows, 2 * cols, device="cuda"),
                    torch.randn(1, 2, 4 * rows, 4 * cols, device="cuda")]
        return [*features, torch.randn(1, 3, 4 * rows, 4 * cols, device="cuda")]

    def make(model):
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, capturable=True)

        def step(f0, f1, f2, target):
            with torch.autocast("cuda", dtype=dtype or torch.float32, enabled=dtype is not None):
                out = model([f0, f1, f2])[-1]
            loss = (out.float() - target).square().mean()
            loss.backward()
            optimizer.step()
            return loss.detach()

        return step, optimizer

    eager_step, eager_optimizer = make(eager_model)
    graph_step, graph_optimizer = make(captured_model)
    first = batch()
    warmup = 2
    step = CapturedStep(graph_step, first, graph_optimizer, warmup=warmup)
    assert step.captured and step.graph is not None
    for _ in range(warmup):  # the warm-up steps are real: the eager twin takes them too
        eager_optimizer.zero_grad(set_to_none=True)
        eager_step(*first)
    start = [p.detach().clone() for p in eager_model.parameters()]
    for inputs in [first, batch(), batch()]:
        got = step(*inputs)
        eager_optimizer.zero_grad(set_to_none=True)
        want = eager_step(*inputs)
        torch.testing.assert_close(got, want, rtol=2e-3 if dtype else 1e-5, atol=0)
    updates = [(p.detach() - s, q.detach() - s) for p, q, s in zip(captured_model.parameters(), eager_model.parameters(), start)]
    got, want = (torch.cat([u[i].flatten() for u in updates]) for i in (0, 1))
    assert (got - want).norm() <= 1e-2 * want.norm(), (got - want).norm() / want.norm()


@pytest.mark.cuda
def test_an_eager_step_in_between_leaves_the_replay_and_its_gradients_intact():
    """An eager step on the same model and optimizer rebinds every .grad; the next replay still reads
    and writes its own gradients, and .grad shows them again afterwards."""
    torch.manual_seed(0)
    model = _mlp().cuda()
    twin = copy.deepcopy(model)
    optimizer, twin_optimizer = (torch.optim.AdamW(m.parameters(), lr=1e-2, capturable=True) for m in (model, twin))
    batches = [(torch.randn(5, 6, device="cuda"), torch.randn(5, 3, device="cuda")) for _ in range(3)]
    step = CapturedStep(_step_fn(model, optimizer), batches[0], optimizer, warmup=1)
    twin_optimizer.zero_grad(set_to_none=True)
    _step_fn(twin, twin_optimizer)(*batches[0])  # the warm-up step, on the twin
    for x, target in batches:
        optimizer.zero_grad(set_to_none=True)
        step.step(x, target)  # eager, rebinding .grad
        _plain_step(twin, twin_optimizer, x, target)
        got = step(x, target)
        want = _plain_step(twin, twin_optimizer, x, target)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
        assert all(p.grad is g for p, g in zip(model.parameters(), step.gradients))
        for p, q in zip(model.parameters(), twin.parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
