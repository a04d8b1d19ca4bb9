"""surge_ops._opdef: one declaration gives the custom op pair (schemas, fakes, autograd) and the eager path,
and both run the backend identically. A toy op stands in for the real ones (na, na2d) tested elsewhere."""

from __future__ import annotations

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
