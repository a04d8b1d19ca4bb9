"""surge_ops._opdef: one declaration gives the custom op pair (schemas, fakes, autograd) and the eager path,
and both run the backend identically. A toy op stands in for the real ones (na, na2d) tested elsewhere."""

from __future__ import annotations

from typing import NamedTuple

import pytest
import torch

from surge_ops._opdef import OpDef


class Scaled:
    """A backend of the toy op: out = alpha * x + y, aux = x.sum(-1) (returned without gradient)."""

    name = "toy"

    def __init__(self):
        self.calls = []

    def forward(self, x, y, config):
        self.calls.append("forward")
        return config.alpha * x + y, x.sum(-1)

    def backward(self, grad_out, x, y, out, aux, config):
        self.calls.append("backward")
        return config.alpha * grad_out, grad_out.clone()


class Config:
    def __init__(self, alpha):
        self.alpha = alpha


BACKEND = Scaled()
TOY = OpDef(
    "surge_ops_test::toy",
    tensors=("x", "y"),
    params={"alpha": float},
    outputs=("out", "aux"),
    differentiable=("out",),
    fake=lambda x, y, alpha: (torch.empty_like(x), x.new_empty(x.shape[:-1])),
    backend=lambda name, *tensors: BACKEND,
    config=lambda alpha: (Config(alpha),),
    params_of=lambda config: (config.alpha,),
)

# One output, a backward that needs no output (proj_residual_mlp's shape of op).
SINGLE = OpDef(
    "surge_ops_test::single",
    tensors=("x",),
    params={"power": int},
    outputs=("out",),
    fake=lambda x, power: torch.empty_like(x),
    backend=lambda name, x: None,
    config=lambda power: (power,),
    params_of=lambda power: (power,),
    forward=lambda backend, tensors, config: tensors[0] ** config[0],
    backward=lambda backend, grads, tensors, outputs, config: (config[0] * tensors[0] ** (config[0] - 1) * grads[0],),
    backward_takes_outputs=False,
)


def inputs(requires_grad=True):
    return [torch.randn(3, 4, dtype=torch.float64, requires_grad=requires_grad) for _ in range(2)]


def test_schemas_follow_the_declaration():
    assert str(TOY.forward_op._opoverload._schema) == (
        "surge_ops_test::toy_forward(Tensor x, Tensor y, float alpha, str backend) -> (Tensor, Tensor)")
    assert str(TOY.backward_op._opoverload._schema) == (
        "surge_ops_test::toy_backward(Tensor grad_out, Tensor x, Tensor y, Tensor out, Tensor aux, float alpha, "
        "str backend) -> (Tensor, Tensor)")
    assert str(SINGLE.backward_op._opoverload._schema) == (
        "surge_ops_test::single_backward(Tensor grad_out, Tensor x, SymInt power, str backend) -> Tensor")
    assert TOY.eager_function.__name__ == "EagerToy"


def test_opcheck_forward_and_backward():
    x, y = inputs()
    torch.library.opcheck(TOY.forward_op, (x, y, 0.5, "toy"))
    out, aux = TOY.forward_op(x.detach(), y.detach(), 0.5, "toy")
    torch.library.opcheck(TOY.backward_op, (torch.randn_like(out), x.detach(), y.detach(), out, aux, 0.5, "toy"))
    torch.library.opcheck(SINGLE.forward_op, (x, 3, "none"))


def test_eager_path_and_custom_op_give_the_same_values_and_gradients():
    x, y = inputs()
    grad = torch.randn(3, 4, dtype=torch.float64)
    BACKEND.calls.clear()
    out, aux = TOY.eager(BACKEND, (x, y), TOY._config(0.5))
    eager = torch.autograd.grad(out, (x, y), grad)
    op_out, op_aux = TOY.forward_op(x, y, *TOY.params_of(Config(0.5)), "toy")
    through_op = torch.autograd.grad(op_out, (x, y), grad)
    assert BACKEND.calls == ["forward", "backward"] * 2
    torch.testing.assert_close(out, op_out, rtol=0, atol=0)
    for a, b, want in zip(eager, through_op, (0.5 * grad, grad)):
        torch.testing.assert_close(a, want, rtol=0, atol=0)
        torch.testing.assert_close(b, want, rtol=0, atol=0)
    assert not aux.requires_grad and not op_aux.requires_grad  # declared without gradient, in both paths


def test_eager_without_gradients_calls_the_forward_alone():
    x, y = inputs(requires_grad=False)
    BACKEND.calls.clear()
    out, aux = TOY.eager(BACKEND, (x, y), TOY._config(2.0))
    assert BACKEND.calls == ["forward"] and out.grad_fn is None
    torch.testing.assert_close(out, 2 * x + y, rtol=0, atol=0)


def test_an_output_that_misses_the_loss_gets_a_zero_gradient():
    x, y = inputs()
    out, _ = TOY.eager(BACKEND, (x, y), TOY._config(0.5))
    loss = x.sum() + 0 * out.sum()
    assert torch.equal(torch.autograd.grad(loss, y, allow_unused=True)[0], torch.zeros_like(y))


def test_single_output_op_and_backward_without_outputs():
    x, _ = inputs()
    out = SINGLE.eager(None, (x,), (3,))
    torch.testing.assert_close(torch.autograd.grad(out.sum(), x)[0], 3 * x.detach() ** 2)
    op_out = SINGLE.forward_op(x, 3, "none")
    torch.testing.assert_close(torch.autograd.grad(op_out.sum(), x)[0], 3 * x.detach() ** 2)
    torch.autograd.gradcheck(lambda t: SINGLE.forward_op(t, 3, "none"), (x,))


def test_compiles_fullgraph():
    x, y = inputs()
    compiled = torch.compile(lambda a, b: TOY.forward_op(a, b, 0.5, "toy")[0] * 2, fullgraph=True, backend="aot_eager")
    out = compiled(x, y)
    torch.testing.assert_close(out, 2 * (0.5 * x + y))
    torch.testing.assert_close(torch.autograd.grad(out.sum(), x)[0], torch.ones_like(x))


def test_declaration_names_its_differentiable_outputs_among_its_outputs():
    with pytest.raises(ValueError, match="differentiable outputs"):
        OpDef("surge_ops_test::bad", tensors=("x",), params={}, outputs=("out",), differentiable=("lse",),
              fake=None, backend=None, config=None, params_of=None)


# ---- what a declaration may add: groups, optional inputs, inputs without gradient, a formula ----------


class Pair(NamedTuple):
    """A group: two schema tensors that reach the backend as one value."""

    a: torch.Tensor
    b: torch.Tensor


class Grouped:
    """out = x * pair.a + pair.b; backward (grad, x, pair) -> (dx, da, db)."""

    name = "grouped"

    def forward(self, x, pair, power):
        assert type(pair) is Pair
        return x * pair.a + pair.b ** power

    def backward(self, grad, x, pair, power):
        assert type(pair) is Pair
        return grad * pair.a, grad * x, grad * power * pair.b ** (power - 1)


GROUPED_BACKEND = Grouped()
GROUPED = OpDef(
    "surge_ops_test::grouped",
    tensors=("x", Pair),
    params={"power": int},
    outputs=("out",),
    fake=lambda x, a, b, power: torch.empty_like(x),
    backend=lambda name, *tensors: GROUPED_BACKEND,
    config=lambda power: (power,),
    params_of=lambda power: (power,),
    backward_takes_outputs=False,
)


def test_a_group_is_flat_in_the_schemas_and_one_value_for_the_backend():
    assert GROUPED.tensors == ("x", "a", "b")
    assert str(GROUPED.forward_op._opoverload._schema) == (
        "surge_ops_test::grouped_forward(Tensor x, Tensor a, Tensor b, SymInt power, str backend) -> Tensor")
    x, a, b = (torch.randn(5, dtype=torch.float64, requires_grad=True) for _ in range(3))
    torch.autograd.gradcheck(lambda *t: GROUPED.eager(GROUPED_BACKEND, t, (2,)), (x, a, b))
    torch.autograd.gradcheck(lambda *t: GROUPED.forward_op(*t, 2, "grouped"), (x, a, b))
    torch.library.opcheck(GROUPED.forward_op, (x, a, b, 2, "grouped"))


class Masked:
    """A pgm-shaped op: the forward returns the loss and its gradient w.r.t. x (over the mask, if any);
    the label y and the mask get no gradient; no backward custom op."""

    name = "masked"

    def forward(self, x, y, mask, compute_grad):
        keep = torch.ones_like(x, dtype=torch.bool) if mask is None else mask
        diff = torch.where(keep, x - y, 0)
        return diff.square().sum(-1), (2 * diff if compute_grad else x.new_empty(0))


MASKED_BACKEND = Masked()
MASKED = OpDef(
    "surge_ops_test::masked",
    tensors=("x", "y", "mask"),
    optional=("mask",),
    grad_inputs=("x",),
    params={"compute_grad": bool},
    outputs=("loss", "grad"),
    differentiable=("loss",),
    fake=lambda x, y, mask, compute_grad: (x.new_empty(x.shape[:-1]), x.new_empty(x.shape if compute_grad else 0)),
    backend=lambda name, *tensors: MASKED_BACKEND,
    config=lambda compute_grad: (compute_grad,),
    params_of=lambda compute_grad: (compute_grad,),
    formula=lambda grads, outputs: (grads[0][:, None] * outputs[1],),
)


@pytest.mark.parametrize("masked", [False, True])
def test_optional_inputs_inputs_without_gradient_and_a_formula(masked):
    assert MASKED.backward_op is None
    assert str(MASKED.forward_op._opoverload._schema) == (
        "surge_ops_test::masked_forward(Tensor x, Tensor y, Tensor? mask, bool compute_grad, str backend) "
        "-> (Tensor, Tensor)")
    x, y = torch.randn(3, 4, dtype=torch.float64, requires_grad=True), torch.randn(3, 4, dtype=torch.float64)
    mask = torch.rand(3, 4) < 0.5 if masked else None
    keep = mask if masked else torch.ones(3, 4, dtype=torch.bool)
    want = torch.where(keep, x - y, 0).square().sum(-1)
    grad = torch.randn(3, dtype=torch.float64)
    want_grad = torch.autograd.grad(want, x, grad, retain_graph=True)[0]
    for run in (lambda: MASKED.eager(MASKED_BACKEND, (x, y, mask), (True,)),
                lambda: MASKED.forward_op(x, y, mask, True, "masked")):
        loss, saved = run()
        assert not saved.requires_grad
        torch.testing.assert_close(loss, want)
        torch.testing.assert_close(torch.autograd.grad(loss, x, grad)[0], want_grad)
    torch.library.opcheck(MASKED.forward_op, (x, y, mask, True, "masked"))
    compiled = torch.compile(lambda a: MASKED.forward_op(a, y, mask, True, "masked")[0].sum(), fullgraph=True,
                             backend="aot_eager")
    torch.testing.assert_close(torch.autograd.grad(compiled(x), x)[0], torch.autograd.grad(want.sum(), x)[0])
    torch.autograd.gradcheck(lambda a: MASKED.forward_op(a, y, mask, True, "masked")[0], (x,))


def test_without_gradients_the_eager_path_calls_the_forward_alone_and_names_come_from_the_declaration():
    x, y = torch.randn(3, 4), torch.randn(3, 4)
    loss, saved = MASKED.eager(MASKED_BACKEND, (x, y, None), (False,))
    assert loss.grad_fn is None and saved.numel() == 0
    assert MASKED.arguments(x, y, None, False) == {"x": x, "y": y, "mask": None, "compute_grad": False}


def test_declaration_checks_its_optional_and_grad_inputs():
    common = dict(params={}, outputs=("out",), fake=None, backend=None, config=None, params_of=None)
    with pytest.raises(ValueError, match="not among"):
        OpDef("surge_ops_test::bad2", tensors=("x",), grad_inputs=("y",), **common)
    with pytest.raises(ValueError, match="cannot take a gradient"):
        OpDef("surge_ops_test::bad3", tensors=("x", "m"), optional=("m",), **common)
