"""NATTEN 0.17's unfused ops for current torch: ``na{1,2,3}d_qk`` and ``na{1,2,3}d_av`` with NATTEN 0.17.5's
signatures, checks and semantics, the older names NATTEN <= 0.17.4 exported, their dispatchers and their
two custom ops (one per kind, every rank).

``na2d_qk(query, key, kernel_size, dilation=1, additional_keys=None, is_causal=False, rpb=None)`` gives
the attention logits ``[B, heads, X, Y, kx * ky + n]`` (no scaling: NAT scales the query first);
``na2d_av(attn, value, kernel_size, dilation=1, additional_values=None, is_causal=False)`` applies
weights of that layout to ``value``. The window and bias rules are in ``reference.py``. A keyword-only
``backend`` (``"triton"``, ``"torch"``, ``None``: the fastest that runs the call) follows NATTEN's
arguments; NATTEN 0.17 had none.
"""

from __future__ import annotations

import math

from torch import Tensor

from .. import _checks
from .._backend import Backend, UnfusedAvBackend, UnfusedQkBackend
from .._checks import per_axis
from .._dispatch import Dispatcher, plain_eager
from .._opdef import OpDef
from .._validation import InvalidType, InvalidValue
from ..na.backends import NotYet
from . import reference
from .reference import UnfusedWindow
from .triton import AV_BACKEND, QK_BACKEND

AXES = {1: "L", 2: "X, Y", 3: "X, Y, Z"}


class NotImplementedForNatten(InvalidValue, NotImplementedError):
    """A combination NATTEN 0.17 refuses with ``NotImplementedError`` (a ``ValueError`` here too)."""


class TorchQK(Backend):
    """The reference (``reference.py``): every case, float64 included."""

    name = "torch"
    forward = staticmethod(reference.qk_forward)
    backward = staticmethod(reference.qk_backward)


class TorchAV(TorchQK):
    forward = staticmethod(reference.av_forward)
    backward = staticmethod(reference.av_backward)


def _no_cuda(op: str) -> NotYet:
    backend = NotYet("cuda", op)
    backend.reason = f"the CUDA kernels have no {op}: the Triton kernels run it on a GPU, the torch reference elsewhere"
    return backend


# (kind, rank) -> the public op's dispatcher; order is preference for backend=None.
DISPATCHERS: dict[tuple[str, int], Dispatcher[UnfusedQkBackend] | Dispatcher[UnfusedAvBackend]] = {}
for _kind, _backends in (("qk", (QK_BACKEND, TorchQK())), ("av", (AV_BACKEND, TorchAV()))):
    for _rank in (1, 2, 3):
        _op = f"na{_rank}d_{_kind}"
        DISPATCHERS[_kind, _rank] = Dispatcher(_op)
        for _backend in (_no_cuda(_op), *_backends):
            DISPATCHERS[_kind, _rank].register(_backend)
dispatchers = list(DISPATCHERS.values())


# ---- checks (NATTEN 0.17.5's: functional.py, utils/checks.py, utils/tensor.py, csrc/.../helpers.h) -----


def check_window(kernel_size, dilation, is_causal, spatial) -> UnfusedWindow:
    """An int or per-axis tuple/list of odd kernels > 1, dilations >= 1 (None: 1), causal bools (None:
    False), with ``kernel * dilation`` within the map on every axis."""
    rank = len(spatial)
    kernel = per_axis(kernel_size, "kernel_size", int, rank)
    dil = per_axis(1 if dilation is None else dilation, "dilation", int, rank)
    causal = per_axis(False if is_causal is None else is_causal, "is_causal", bool, rank)
    for axis, (k, d, length) in enumerate(zip(kernel, dil, spatial)):
        if k < 2 or k % 2 == 0:
            raise InvalidValue("kernel_size", "must be odd and > 1 on every axis (NATTEN 0.17's unfused ops "
                               "take odd kernels only)", kernel_size)
        if d < 1:
            raise InvalidValue("dilation", "must be >= 1 on every axis", dilation)
        if k * d > length:
            raise InvalidValue("kernel_size * dilation", f"must fit the map's axis {axis} of length {length}",
                               shown=f"{k} * {d} = {k * d}")
    return UnfusedWindow(kernel, dil, causal)


def check_map(t, name: str, rank: int, what: str = "head_dim") -> None:
    _checks.floating(t, name)
    if t.is_nested:
        raise InvalidType(name, "must not be a nested tensor (NATTEN 0.17's nested path is not supported)",
                          shown="a nested tensor")
    if t.dim() != rank + 3:
        raise InvalidValue(name, f"must be [batch, heads, {AXES[rank]}, {what}] ({rank + 3}-D)", t,
                           shown=f"shape {tuple(t.shape)}")


def check_extra(t, name: str, like: Tensor, like_name: str, dim: int):
    """None, or ``[batch, heads, n, dim]`` with ``like``'s batch, heads, dtype and device."""
    if t is None:
        return like.new_empty(like.shape[0], like.shape[1], 0, dim)
    _checks.floating(t, name)
    B, H = like.shape[:2]
    if t.dim() != 4 or t.shape[:2] != (B, H) or t.shape[3] != dim:
        raise InvalidValue(name, f"must be [batch, heads, n, head_dim] = [{B}, {H}, n, {dim}]", t,
                           shown=f"shape {tuple(t.shape)}")
    _checks.same_device_dtype({like_name: like, name: t})
    return t.contiguous()


def check_qk(rank, query, key, kernel_size, dilation, additional_keys, is_causal, rpb):
    """(query, key, rpb or an empty tensor, additional keys or [B, H, 0, D], window), checked, contiguous as
    NATTEN makes them, ``rpb`` in key's dtype (NATTEN casts it)."""
    check_map(query, "query", rank)
    check_map(key, "key", rank)
    _checks.same_device_dtype({"query": query, "key": key})
    if key.shape != query.shape:
        raise InvalidValue("key", f"must have query's shape {tuple(query.shape)}", key,
                           shown=f"shape {tuple(key.shape)}")
    _checks.at_least_one("query", query.shape[1], "heads", query.shape)
    _checks.at_least_one("query", query.shape[-1], "head_dim", query.shape)
    window = check_window(kernel_size, dilation, is_causal, query.shape[2:-1])
    if rpb is None:
        rpb = query.new_empty(0)
    else:
        _checks.floating(rpb, "rpb")
        if any(window.is_causal):
            raise NotImplementedForNatten("rpb", "is not defined with causal axes (NATTEN 0.17 raises "
                                          "NotImplementedError)", shown=f"is_causal={window.is_causal}")
        shape = (query.shape[1], *(2 * k - 1 for k in window.kernel_size))
        if tuple(rpb.shape) != shape:
            raise InvalidValue("rpb", f"must be [heads, 2 * kernel_size - 1 per axis] = {list(shape)}", rpb,
                               shown=f"shape {tuple(rpb.shape)}")
        if rpb.device != query.device:
            raise InvalidValue("rpb", f"must be on query's device {query.device}", rpb, shown=f"{rpb.device}")
        rpb = rpb.to(key.dtype).contiguous()
    extra = check_extra(additional_keys, "additional_keys", query, "query", query.shape[-1])
    return query.contiguous(), key.contiguous(), rpb, extra, window


def check_av(rank, attn, value, kernel_size, dilation, additional_values, is_causal):
    """(attn in value's dtype, value, additional values or [B, H, 0, D], window), checked, contiguous."""
    check_map(attn, "attn", rank, "kernel weights")
    check_map(value, "value", rank)
    if attn.device != value.device:
        raise InvalidValue("attn", f"must be on value's device {value.device}", attn, shown=f"{attn.device}")
    if attn.shape[:-1] != value.shape[:-1]:
        raise InvalidValue("attn", f"must match value {tuple(value.shape)} in batch, heads and {AXES[rank]}", attn,
                           shown=f"shape {tuple(attn.shape)}")
    _checks.at_least_one("value", value.shape[1], "heads", value.shape)
    _checks.at_least_one("value", value.shape[-1], "head_dim", value.shape)
    window = check_window(kernel_size, dilation, is_causal, value.shape[2:-1])
    extra = check_extra(additional_values, "additional_values", value, "value", value.shape[-1])
    K, n = math.prod(window.kernel_size), extra.shape[2]
    if attn.shape[-1] != K + n:
        what = f"{K} window weights" + (f" and {n} for the additional values" if n else "")
        raise InvalidValue("attn", f"must have {K + n} weights per query ({what}) in its last dim", attn,
                           shown=f"shape {tuple(attn.shape)}")
    return attn.to(value.dtype).contiguous(), value.contiguous(), extra, window


# ---- the custom ops -----------------------------------------------------------------------------------


def _window_config(kernel_size, dilation, is_causal) -> tuple[UnfusedWindow]:
    return (UnfusedWindow(tuple(kernel_size), tuple(dilation), tuple(is_causal)),)


PARAMS = {"kernel_size": list[int], "dilation": list[int], "is_causal": list[bool]}

QK = OpDef(
    "surge_ops::na_qk",
    tensors=("query", "key", "rpb", "additional_keys"),
    params=PARAMS,
    outputs=("attn",),
    fake=lambda query, key, rpb, extra, kernel_size, *_: query.new_empty(
        (*query.shape[:-1], math.prod(kernel_size) + extra.shape[2])),
    backend=lambda name, query, *_: DISPATCHERS["qk", query.dim() - 3].get(name),
    config=_window_config,
    params_of=lambda window: tuple(map(list, window)),
    backward_takes_outputs=False,
)
AV = OpDef(
    "surge_ops::na_av",
    tensors=("attn", "value", "additional_values"),
    params=PARAMS,
    outputs=("out",),
    fake=lambda attn, value, *_: value.new_empty(value.shape),
    backend=lambda name, attn, *_: DISPATCHERS["av", attn.dim() - 3].get(name),
    config=_window_config,
    params_of=lambda window: tuple(map(list, window)),
    backward_takes_outputs=False,
)
na_qk_forward, na_qk_backward = QK.forward_op, QK.backward_op
na_av_forward, na_av_backward = AV.forward_op, AV.backward_op


def run(op: OpDef, kind: str, rank: int, backend, tensors: tuple, window: UnfusedWindow) -> Tensor:
    """The op on the chosen backend: straight onto it in plain eager mode, else through the custom op. An
    empty batch runs the reference whatever was asked for (after checking the name)."""
    dispatcher = DISPATCHERS[kind, rank]
    if _checks.empty_batch(tensors[0]):
        chosen = dispatcher.reference(backend)
    else:
        chosen = dispatcher.select(backend, *tensors, window, stacklevel=5)
    if plain_eager(*tensors):
        return op.eager(chosen, tensors, (window,))
    return op.forward_op(*tensors, *op.params_of(window), chosen.name)


def _qk(rank, query, key, kernel_size, dilation, additional_keys, is_causal, rpb, backend) -> Tensor:
    *tensors, window = check_qk(rank, query, key, kernel_size, dilation, additional_keys, is_causal, rpb)
    return run(QK, "qk", rank, backend, tuple(tensors), window)


def _av(rank, attn, value, kernel_size, dilation, additional_values, is_causal, backend) -> Tensor:
    *tensors, window = check_av(rank, attn, value, kernel_size, dilation, additional_values, is_causal)
    return run(AV, "av", rank, backend, tuple(tensors), window)


# ---- the public functions: NATTEN 0.17.5's signatures ---------------------------------------------


def na1d_qk(query, key, kernel_size, dilation=1, additional_keys=None, is_causal=False, rpb=None, *, backend=None):
    return _qk(1, query, key, kernel_size, dilation, additional_keys, is_causal, rpb, backend)


def na2d_qk(query, key, kernel_size, dilation=1, additional_keys=None, is_causal=False, rpb=None, *, backend=None):
    return _qk(2, query, key, kernel_size, dilation, additional_keys, is_causal, rpb, backend)


def na3d_qk(query, key, kernel_size, dilation=1, additional_keys=None, is_causal=False, rpb=None, *, backend=None):
    return _qk(3, query, key, kernel_size, dilation, additional_keys, is_causal, rpb, backend)


def na1d_av(attn, value, kernel_size, dilation=1, additional_values=None, is_causal=False, *, backend=None):
    return _av(1, attn, value, kernel_size, dilation, additional_values, is_causal, backend)


def na2d_av(attn, value, kernel_size, dilation=1, additional_values=None, is_causal=False, *, backend=None):
    return _av(2, attn, value, kernel_size, dilation, additional_values, is_causal, backend)


def na3d_av(attn, value, kernel_size, dilation, additional_values=None, is_causal=False, *, backend=None):
    # NATTEN 0.17.5 gives na3d_av's dilation no default (its 1-D and 2-D forms default to 1).
    return _av(3, attn, value, kernel_size, dilation, additional_values, is_causal, backend)


QK_DOC = """{rank}-D neighborhood attention logits, NATTEN 0.17.5's ``natten.functional.na{rank}d_qk``.

    ``query``, ``key``: ``[B, heads, {axes}, D]`` (heads first), one shape. Returns ``[B, heads, {axes},
    K + n]``: ``query . key`` (unscaled) for the ``K = prod(kernel_size)`` keys of each query's window,
    row-major over the axes' slots, ``-inf`` at the slots a causal window masks; plus ``rpb[h, key - query
    + kernel_size - 1]`` per axis (``rpb [heads, 2 k - 1, ...]``, in-group offsets with dilation; not
    with causal axes); then ``query . additional_keys[:, :, t]`` for each of the ``n`` additional keys
    (``[B, heads, n, D]``). ``kernel_size`` odd, > 1; ``dilation``, ``is_causal`` an int / bool or one per
    axis. ``backend`` (keyword only, not NATTEN's): ``"triton"``, ``"torch"`` or ``None``. Gradients
    reach ``query``, ``key``, ``rpb`` and ``additional_keys``.
    """

AV_DOC = """{rank}-D neighborhood attention output, NATTEN 0.17.5's ``natten.functional.na{rank}d_av``.

    ``attn``: ``[B, heads, {axes}, K + n]`` weights in ``na{rank}d_qk``'s layout (cast to value's dtype, as
    NATTEN does; the slots a causal window masks are ignored), ``value``: ``[B, heads, {axes}, D]``,
    ``additional_values``: ``[B, heads, n, D]`` for the last ``n`` weights. Returns ``[B, heads, {axes},
    D]``. Gradients reach ``attn``, ``value`` and ``additional_values``.
    """

for _rank, _qk_fn, _av_fn in ((1, na1d_qk, na1d_av), (2, na2d_qk, na2d_av), (3, na3d_qk, na3d_av)):
    _qk_fn.__doc__ = QK_DOC.format(rank=_rank, axes=AXES[_rank])
    _av_fn.__doc__ = AV_DOC.format(rank=_rank, axes=AXES[_rank])


# ---- NATTEN <= 0.17.4's older names (0.17.5 dropped them), with their signatures ------------------


def natten1dqkrpb(query, key, rpb, kernel_size, dilation):
    """``na1d_qk`` under its NATTEN <= 0.17.4 name: ``(query, key, rpb, kernel_size, dilation)``, ints."""
    return na1d_qk(query, key, kernel_size=(kernel_size,), dilation=(dilation,), rpb=rpb)


def natten2dqkrpb(query, key, rpb, kernel_size, dilation):
    """``na2d_qk`` under its NATTEN <= 0.17.4 name (what ``transformers``' NAT and DiNAT call): one int kernel and
    dilation for both axes."""
    return na2d_qk(query, key, kernel_size=(kernel_size, kernel_size), dilation=(dilation, dilation), rpb=rpb)


def natten3dqkrpb(query, key, rpb, kernel_size_d, kernel_size, dilation_d, dilation):
    """``na3d_qk`` under its NATTEN <= 0.17.4 name: depth kernel and dilation, then those of the two other axes."""
    return na3d_qk(query, key, kernel_size=(kernel_size_d, kernel_size, kernel_size),
                   dilation=(dilation_d, dilation, dilation), rpb=rpb)


def natten1dqk(query, key, kernel_size, dilation):
    """``natten1dqkrpb`` without a bias."""
    return na1d_qk(query, key, kernel_size=(kernel_size,), dilation=(dilation,))


def natten2dqk(query, key, kernel_size, dilation):
    """``natten2dqkrpb`` without a bias."""
    return na2d_qk(query, key, kernel_size=(kernel_size, kernel_size), dilation=(dilation, dilation))


def natten3dqk(query, key, kernel_size_d, kernel_size, dilation_d, dilation):
    """``natten3dqkrpb`` without a bias."""
    return na3d_qk(query, key, kernel_size=(kernel_size_d, kernel_size, kernel_size),
                   dilation=(dilation_d, dilation, dilation))


def natten1dav(attn, value, kernel_size, dilation):
    """``na1d_av`` under its NATTEN <= 0.17.4 name."""
    return na1d_av(attn, value, kernel_size=(kernel_size,), dilation=(dilation,))


def natten2dav(attn, value, kernel_size, dilation):
    """``na2d_av`` under its NATTEN <= 0.17.4 name (what ``transformers``' NAT and DiNAT call)."""
    return na2d_av(attn, value, kernel_size=(kernel_size, kernel_size), dilation=(dilation, dilation))


def natten3dav(attn, value, kernel_size_d, kernel_size, dilation_d, dilation):
    """``na3d_av`` under its NATTEN <= 0.17.4 name."""
    return na3d_av(attn, value, kernel_size=(kernel_size_d, kernel_size, kernel_size),
                   dilation=(dilation_d, dilation, dilation))


PUBLIC = ["na1d_qk", "na1d_av", "na2d_qk", "na2d_av", "na3d_qk", "na3d_av"]
OLD_NAMES = ["natten1dqkrpb", "natten1dqk", "natten1dav", "natten2dqkrpb", "natten2dqk", "natten2dav",
             "natten3dqkrpb", "natten3dqk", "natten3dav"]
