"""``surge_ops.na2d``: the public signature, its checks, the custom ops and their autograd."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .. import _checks
from .._checks import Neighborhood
from .._validation import InvalidValue
from .._dispatch import Dispatcher, kernel_backends, plain_eager, records_grad
from .backends import NattenBackend, TorchBackend

# Order is preference for backend=None; the kernels register themselves in front of the reference.
dispatcher = Dispatcher("na2d")


for _backend in (*kernel_backends(__package__), NattenBackend(), TorchBackend()):
    dispatcher.register(_backend)


def check_inputs(query: Tensor, key: Tensor, value: Tensor) -> None:
    tensors = {"query": query, "key": key, "value": value}
    for name, t in tensors.items():
        _checks.floating(t, name)
        if t.dim() != 5:
            raise InvalidValue(name, "must be [batch, X, Y, heads, head_dim] (5-D)", t, shown=f"shape {tuple(t.shape)}")
    _checks.same_device_dtype(tensors)
    B, X, Y, H, D = query.shape
    if key.shape[:3] != (B, X, Y) or key.shape[4] != D:  # key against query first: it names the one that is off
        raise InvalidValue("key", f"must match query {tuple(query.shape)} in batch, X, Y and head_dim", key,
                           shown=f"shape {tuple(key.shape)}")
    if key.shape != value.shape:
        raise InvalidValue("value", f"must have key's shape {tuple(key.shape)}", value, shown=f"shape {tuple(value.shape)}")
    _checks.at_least_one("query", H, "heads", query.shape)
    _checks.at_least_one("query", D, "head_dim", query.shape)
    _checks.at_least_one("key", key.shape[3], "heads", key.shape)
    if H % key.shape[3]:
        raise InvalidValue("key", f"must have a number of heads that divides query's {H}", key,
                           shown=f"{key.shape[3]} heads")


def na2d(
    query: Tensor,
    key: Tensor,
    value: Tensor,
    kernel_size: int | Sequence[int],
    dilation: int | Sequence[int] = 1,
    is_causal: bool | Sequence[bool] = False,
    scale: float | None = None,
    *,
    backend: str | None = None,
) -> Tensor:
    """2-D neighborhood attention, a drop-in for ``natten.na2d``.

    ``query``/``key``/``value`` are ``[B, X, Y, heads, D]`` (key/value heads may divide query heads).
    Each query attends to the ``kernel_size`` window around it (shifted inward at the borders,
    NATTEN's rule); ``dilation`` and ``is_causal`` take an int/bool or a per-axis pair; ``scale=None``
    means ``D ** -0.5``. ``backend`` is one of ``"cuda"``, ``"triton"``, ``"natten"``, ``"torch"`` or
    ``None`` for the fastest that supports the call (``surge_ops.backends()`` lists them).
    An empty batch (``B = 0``) gives an empty output (and empty gradients); docs/ops.md lists what each
    argument accepts and where backends differ on non-finite inputs.
    """
    check_inputs(query, key, value)
    nb = _checks.neighborhood(kernel_size, dilation, is_causal, query.shape[1:3])
    scale = _checks.resolve_scale(scale, query.shape[-1])
    if _checks.empty_batch(query):
        chosen = dispatcher.reference(backend)
    else:
        chosen = dispatcher.select(backend, query, key, value, nb, scale)
    if hasattr(chosen, "delegate"):
        return chosen.delegate(query, key, value, nb, scale)
    if plain_eager(query, key, value):
        if records_grad(query, key, value):
            return EagerNa2d.apply(query, key, value, chosen, nb, scale)
        return chosen.forward(query, key, value, nb, scale)[0]
    out, _ = na2d_forward(query, key, value, *_flat(nb), scale, chosen.name)
    return out


def _flat(nb: Neighborhood):
    return list(nb.kernel_size), list(nb.dilation), list(nb.is_causal)


@torch.library.custom_op("surge_ops::na2d_forward", mutates_args=())
def na2d_forward(
    query: Tensor, key: Tensor, value: Tensor, kernel_size: list[int], dilation: list[int],
    is_causal: list[bool], scale: float, backend: str,
) -> tuple[Tensor, Tensor]:
    nb = Neighborhood(tuple(kernel_size), tuple(dilation), tuple(is_causal))
    out, lse = dispatcher.get(backend).forward(query, key, value, nb, scale)
    return out, lse


@na2d_forward.register_fake
def _(query, key, value, kernel_size, dilation, is_causal, scale, backend):
    return torch.empty_like(query), query.new_empty(query.shape[:-1], dtype=torch.float32)


@torch.library.custom_op("surge_ops::na2d_backward", mutates_args=())
def na2d_backward(
    grad_out: Tensor, query: Tensor, key: Tensor, value: Tensor, out: Tensor, lse: Tensor,
    kernel_size: list[int], dilation: list[int], is_causal: list[bool], scale: float, backend: str,
) -> tuple[Tensor, Tensor, Tensor]:
    nb = Neighborhood(tuple(kernel_size), tuple(dilation), tuple(is_causal))
    dq, dk, dv = dispatcher.get(backend).backward(grad_out, query, key, value, out, lse, nb, scale)
    return dq, dk, dv


@na2d_backward.register_fake
def _(grad_out, query, key, value, out, lse, kernel_size, dilation, is_causal, scale, backend):
    return torch.empty_like(query), torch.empty_like(key), torch.empty_like(value)


def _setup_context(ctx, inputs, output):
    query, key, value, *params = inputs
    ctx.params = params
    ctx.save_for_backward(query, key, value, *output)


def _backward(ctx, grad_out, grad_lse):
    query, key, value, out, lse = ctx.saved_tensors
    dq, dk, dv = na2d_backward(grad_out.contiguous(), query, key, value, out, lse, *ctx.params)
    return dq, dk, dv, None, None, None, None, None


na2d_forward.register_autograd(_backward, setup_context=_setup_context)


class EagerNa2d(torch.autograd.Function):
    """The custom op's autograd, straight onto the backend: for plain eager calls (see plain_eager)."""

    @staticmethod
    def forward(ctx, query, key, value, backend, nb: Neighborhood, scale: float):
        out, lse = backend.forward(query, key, value, nb, scale)
        ctx.save_for_backward(query, key, value, out, lse)
        ctx.backend, ctx.nb, ctx.scale = backend, nb, scale
        return out

    @staticmethod
    def backward(ctx, grad_out):
        query, key, value, out, lse = ctx.saved_tensors
        dq, dk, dv = ctx.backend.backward(grad_out.contiguous(), query, key, value, out, lse, ctx.nb, ctx.scale)
        return dq, dk, dv, None, None, None
