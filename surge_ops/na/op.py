"""``surge_ops.na1d`` / ``na2d`` / ``na3d``: NATTEN 0.21's signature, its checks, the choice of backend, and
the custom op of the general case (any rank, stride, additional keys/values).

One function body serves the three ranks (:func:`define`). A call is either

* **plain**: ``na2d`` with stride 1 and no additional keys/values, which the 2-D kernels run; it goes
  through na2d's own custom op (``surge_ops::na2d_forward``, ``na2d/op.py``), unchanged; or
* **general**: everything else; it goes through ``surge_ops::na_forward`` / ``na_backward`` here,
  whose backends take the window and the additional keys/values (``backends.py``).

Each rank has its dispatcher (``DISPATCHERS``; na2d registers its own): which backend takes which case,
and why the others do not, is ``dispatcher.explain(...)`` of the call (docs/ops.md has the table).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from .. import _checks
from .. import _validation as check
from .._checks import Window
from .._backend import NaBackend
from .._dispatch import KERNEL_PREFERENCE, Dispatcher, plain_eager
from .._opdef import OpDef
from .._validation import InvalidValue
from . import natten_args, triton
from .backends import NattenBackend, NotYet, TorchBackend
from .reference import accumulation_dtype

AXES = {1: ("L",), 2: ("X", "Y"), 3: ("X", "Y", "Z")}

# Rank -> the op's dispatcher (na2d's is registered by na2d/op.py, which owns the 2-D kernels). Order
# is preference for backend=None (_dispatch.KERNEL_PREFERENCE: no CUDA kernels of rank 1 or 3 yet, then
# the general Triton kernels), then natten and the reference.
DISPATCHERS: dict[int, Dispatcher[NaBackend]] = {}
for _rank in (1, 3):
    DISPATCHERS[_rank] = Dispatcher(f"na{_rank}d", aliases=natten_args.NATTEN_NAMES)
    for _backend in (NotYet("cuda", f"na{_rank}d"), triton.BACKEND, NattenBackend(), TorchBackend()):
        DISPATCHERS[_rank].register(_backend)
dispatchers = [DISPATCHERS[1], DISPATCHERS[3]]


# ---- checks -------------------------------------------------------------------------------------


def layout(rank: int) -> str:
    return ", ".join(AXES[rank])


def check_inputs(query: Tensor, key: Tensor, value: Tensor, rank: int) -> None:
    tensors = {"query": query, "key": key, "value": value}
    for name, t in tensors.items():
        _checks.floating(t, name)
        if t.dim() != rank + 3:
            raise InvalidValue(name, f"must be [batch, {layout(rank)}, heads, head_dim] ({rank + 3}-D)", t,
                               shown=f"shape {tuple(t.shape)}")
    _checks.same_device_dtype(tensors)
    H, D = query.shape[-2], query.shape[-1]
    # key against query first: it names the one that is off
    if key.shape[: rank + 1] != query.shape[: rank + 1] or key.shape[-1] != D:
        raise InvalidValue("key", f"must match query {tuple(query.shape)} in batch, {layout(rank)} and head_dim", key,
                           shown=f"shape {tuple(key.shape)}")
    if value.shape[:-1] != key.shape[:-1]:  # its head dim may differ (NATTEN's head_dim_v)
        raise InvalidValue("value", f"must match key {tuple(key.shape)} in batch, {layout(rank)} and heads", value,
                           shown=f"shape {tuple(value.shape)}")
    _checks.at_least_one("query", H, "heads", query.shape)
    _checks.at_least_one("query", D, "head_dim", query.shape)
    _checks.at_least_one("key", key.shape[-2], "heads", key.shape)
    _checks.at_least_one("value", value.shape[-1], "head_dim", value.shape)
    if H % key.shape[-2]:
        raise InvalidValue("key", f"must have a number of heads that divides query's {H}", key,
                           shown=f"{key.shape[-2]} heads")


def check_additional(key: Tensor, value: Tensor, additional_keys, additional_values) -> tuple[Tensor, Tensor] | None:
    """NATTEN's rules: both or neither; keys ``[batch, n, heads_kv, head_dim]`` like key's batch, heads and
    head dim, values the same with value's head dim, on key's device and in its dtype. None for no
    additional token (n = 0 counts as none)."""
    if (additional_keys is None) != (additional_values is None):
        raise InvalidValue("additional_keys and additional_values", "must both be tensors or both be None",
                           shown=f"{type(additional_keys).__name__} and {type(additional_values).__name__}")
    tensors = {"additional_keys": additional_keys, "additional_values": additional_values}
    B, H_kv = key.shape[0], key.shape[-2]
    for (name, t), (of, D) in zip(tensors.items(), (("key's", key.shape[-1]), ("value's", value.shape[-1]))):
        _checks.floating(t, name)
        if t.dim() != 4 or t.shape[0] != B or t.shape[2:] != (H_kv, D):
            raise InvalidValue(name, f"must be [batch, n, heads_kv, head_dim] = [{B}, n, {H_kv}, {D}] ({of})", t,
                               shown=f"shape {tuple(t.shape)}")
    _checks.same_device_dtype({"key": key, **tensors})
    if additional_values.shape[1] != additional_keys.shape[1]:
        raise InvalidValue("additional_values", f"must hold additional_keys' {additional_keys.shape[1]} tokens",
                           additional_values, shown=f"shape {tuple(additional_values.shape)}")
    return None if additional_keys.shape[1] == 0 else (additional_keys, additional_values)


# ---- the general case's custom op ---------------------------------------------------------------


def attention_fake(query, key, value, *rest):
    """Outputs of an attention op: out like query with value's head dim, lse ``[B, *spatial, heads]`` in the
    accumulation dtype."""
    return (query.new_empty((*query.shape[:-1], value.shape[-1])),
            query.new_empty(query.shape[:-1], dtype=accumulation_dtype(query.dtype)))


def _forward(backend, tensors, config):
    query, key, value, extra_keys, extra_values = tensors
    window, scale = config
    return backend.forward(query, key, value, window, scale, extra_keys, extra_values)


def _backward(backend, grads, tensors, outputs, config):
    (grad_out,), (query, key, value, extra_keys, extra_values) = grads, tensors
    window, scale = config
    return backend.backward(grad_out, query, key, value, *outputs, window, scale, extra_keys, extra_values)


GENERAL = OpDef(
    "surge_ops::na",
    tensors=("query", "key", "value", "additional_keys", "additional_values"),
    params={"kernel_size": list[int], "stride": list[int], "dilation": list[int], "is_causal": list[bool],
            "scale": float},
    outputs=("out", "lse"),
    differentiable=("out",),
    fake=attention_fake,
    backend=lambda name, query, *_: DISPATCHERS[query.dim() - 3].get(name),
    config=lambda kernel_size, stride, dilation, is_causal, scale: (
        Window(tuple(kernel_size), tuple(stride), tuple(dilation), tuple(is_causal)), scale),
    params_of=lambda window, scale: (*map(list, window), scale),
    forward=_forward,
    backward=_backward,
)
na_forward, na_backward, EagerNa = GENERAL.forward_op, GENERAL.backward_op, GENERAL.eager_function


def run_general(tensors: tuple, window: Window, scale: float, chosen) -> tuple[Tensor, Tensor]:
    """(out, lse) of a general call on the chosen backend: straight onto it in plain eager mode, else
    through the custom op."""
    if plain_eager(*tensors):
        return GENERAL.eager(chosen, tensors, (window, scale))
    return na_forward(*tensors, *GENERAL.params_of(window, scale), chosen.name)


# ---- the public functions -----------------------------------------------------------------------


def choose(dispatcher: Dispatcher, backend, args: tuple, empty: bool):
    """The backend for a call (``args`` as its backends take them) and the natten options it implies:
    our names as the dispatcher resolves them, NATTEN's by natten_args' mapping."""
    if backend in natten_args.NATTEN_NAMES:
        if empty:
            return dispatcher.get("torch"), None
        if backend == natten_args.NATTEN_FLEX_NAME:
            chosen = dispatcher.select_alias(backend, ("natten",), *args, automatic=False, stacklevel=4)
            return chosen, {"backend": backend}
        return dispatcher.select_alias(backend, KERNEL_PREFERENCE, *args, stacklevel=4), None
    if empty:
        return dispatcher.reference(backend), None
    return dispatcher.select(backend, *args, stacklevel=4), None


DOC = """{rank}-D neighborhood attention, a drop-in for ``natten.na{rank}d`` (NATTEN 0.21: the same arguments,
    order and defaults).

    ``query``/``key``/``value`` are ``[B, {layout}, heads, D]`` (key/value heads may divide query heads:
    GQA/MQA; value's head dim may differ, and the output takes it). Each query attends to its ``kernel_size`` window (NATTEN's rule: shifted inward at the
    borders; ``stride`` groups queries per axis, each group using its leader's window; ``dilation``;
    ``is_causal`` per axis; even kernels) and to every ``additional_keys``/``additional_values`` token
    (``[B, n, heads_kv, D]``), one softmax over both (NATTEN's log-sum-exp merge). ``kernel_size``,
    ``stride``, ``dilation`` and ``is_causal`` take a scalar or one value per axis. ``scale=None``
    means ``D ** -0.5``; ``scale=0.0`` is honoured (NATTEN reads 0 as its default). ``return_lse``
    also returns the natural-log log-sum-exp ``[B, {layout}, heads]`` (fp32; float64 for float64
    inputs), as natten returns it; it carries no gradient, as natten's (its backward ignores it).

    ``backend``: ``"cuda"``, ``"triton"``, ``"natten"``, ``"torch"``, NATTEN's names (``"cutlass-fna"``,
    ``"hopper-fna"``, ``"blackwell-fna"``: our fastest kernel for the call; ``"flex-fna"``: natten's
    flex attention through the ``natten`` backend) or ``None`` for the fastest that supports the call;
    a backend that cannot run it falls back visibly (``surge_ops.backends()`` lists them). NATTEN's
    performance keywords (``attention_kwargs``, the tile shapes, ``backward_kv_splits``,
    ``backward_use_pt_reduction``, ``run_persistent_kernel``, ``kernel_schedule``, ``torch_compile``)
    are checked as NATTEN checks them, change no result, and reach natten only where it runs the call.
    An empty batch gives an empty output; docs/ops.md has the argument-by-argument table.
    """


def define(rank: int, dispatcher: Dispatcher, run_plain: Callable | None = None) -> Callable:
    """The public ``na{rank}d``. ``run_plain(query, key, value, nb, scale, chosen) -> (out, lse)`` runs
    the plain case (na2d's kernels); without it, every call is general."""

    def na(query, key, value, kernel_size, stride=1, dilation=1, is_causal=False, scale=None,
           additional_keys=None, additional_values=None, attention_kwargs=None, backend=None,
           q_tile_shape=None, kv_tile_shape=None, backward_q_tile_shape=None, backward_kv_tile_shape=None,
           backward_kv_splits=None, backward_use_pt_reduction=False, run_persistent_kernel=True,
           kernel_schedule=None, torch_compile=False, return_lse=False):
        check_inputs(query, key, value, rank)
        extra = None
        if additional_keys is not None or additional_values is not None:
            extra = check_additional(key, value, additional_keys, additional_values)
        if (attention_kwargs is None and q_tile_shape is None and kv_tile_shape is None
                and backward_q_tile_shape is None and backward_kv_tile_shape is None and backward_kv_splits is None
                and backward_use_pt_reduction is False and run_persistent_kernel is True and kernel_schedule is None
                and torch_compile is False):
            options = None  # NATTEN's performance keywords at their defaults: nothing to check or pass on
        else:
            options = natten_args.options(rank, attention_kwargs, q_tile_shape, kv_tile_shape, backward_q_tile_shape,
                                          backward_kv_tile_shape, backward_kv_splits, backward_use_pt_reduction,
                                          run_persistent_kernel, kernel_schedule, torch_compile)
        if return_lse is not False and return_lse is not True:
            check.boolean("return_lse", return_lse)
        empty = _checks.empty_batch(query)
        nb = None
        # the plain case (na2d's kernels) also needs value's head dim to be key's
        plain = run_plain is not None and extra is None and value.shape[-1] == key.shape[-1]
        if plain and type(stride) is int and stride == 1 and dilation is not None and is_causal is not None:
            nb = _checks.neighborhood(kernel_size, dilation, is_causal, query.shape[1:3])
        else:
            window = _checks.window(kernel_size, stride, dilation, is_causal, query.shape[1:-2])
            if plain:
                nb = window.plain()
        scale = _checks.resolve_scale(scale, query.shape[-1])
        if nb is not None:  # the plain case
            args = (query, key, value, nb, scale)
        else:
            if extra is None:  # no additional token: n = 0 of them (the custom op's schema has no optional tensor)
                extra = tuple(query.new_empty(query.shape[0], 0, *t.shape[-2:]) for t in (key, value))
            args = (query, key, value, window, scale, *extra)
        chosen, natten_options = choose(dispatcher, backend, args, empty)
        if options and chosen.name != "natten":
            natten_args.ignored(dispatcher.op, chosen.name, options)
        if chosen.delegate is not None:
            if natten_options is not None:
                options = {**(options or {}), **natten_options}
            return chosen.delegate(*args, return_lse=return_lse, options=options)
        if nb is not None:
            out, lse = run_plain(query, key, value, nb, scale, chosen)
        else:
            out, lse = run_general((query, key, value, *extra), window, scale, chosen)
        return (out, lse) if return_lse else out

    na.__name__ = na.__qualname__ = f"na{rank}d"
    na.__doc__ = DOC.format(rank=rank, layout=layout(rank))
    return na


na1d = define(1, DISPATCHERS[1])
na3d = define(3, DISPATCHERS[3])
