"""``surge_ops.na2d``: the public signature, its checks, and its custom ops and eager path (one
``OpDef`` declaration, ``surge_ops._opdef``)."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .. import _checks
from .._checks import Neighborhood
from .._validation import InvalidValue
from .._dispatch import Dispatcher, kernel_backends, plain_eager
from .._opdef import OpDef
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
        return PLAIN.eager(chosen, (query, key, value), (nb, scale))[0]
    out, _ = na2d_forward(query, key, value, *PLAIN.params_of(nb, scale), chosen.name)
    return out


def attention_fake(query, *rest):
    """Outputs of an attention op: out like query, lse ``[B, X, Y, heads]`` in fp32."""
    return torch.empty_like(query), query.new_empty(query.shape[:-1], dtype=torch.float32)


PLAIN = OpDef(
    "surge_ops::na2d",
    tensors=("query", "key", "value"),
    params={"kernel_size": list[int], "dilation": list[int], "is_causal": list[bool], "scale": float},
    outputs=("out", "lse"),
    differentiable=("out",),
    fake=attention_fake,
    backend=lambda name, *tensors: dispatcher.get(name),
    config=lambda kernel_size, dilation, is_causal, scale: (
        Neighborhood(tuple(kernel_size), tuple(dilation), tuple(is_causal)), scale),
    params_of=lambda nb, scale: (*map(list, nb), scale),
)
na2d_forward, na2d_backward, EagerNa2d = PLAIN.forward_op, PLAIN.backward_op, PLAIN.eager_function
