"""Decoder weights cast to the autocast dtype once per weight version, not once per call.

Under autocast every Linear and conv recasts its fp32 weight and bias on each call: at inference a
bf16 NAD forward makes about 150 such casts (ConvStack-L about 90), each an op the host dispatches
and a kernel the GPU runs, in eager mode and inside a CUDA graph alike (docs/performance.md). The
weights do not change between inference calls, so :func:`autocast_weight` keeps each cast and hands
it out again until the weight changes: the same tensor a recast would give, value for value, so the
results are bit-identical to autocast's.

The cache serves only calls where the cast is not part of autograd (grad mode off, or a weight that
needs no gradient): a training step still casts through autocast, whose backward reaches the fp32
weight. It is keyed by the weight's version counter and storage, so an optimizer step,
``load_state_dict`` or ``module.to(...)`` is seen on the next call; a changed weight of the same shape
is recast into the cached tensor in place, so a CUDA graph that reads it stays valid once
:func:`refresh` has run before its replay (:func:`recording` says which casts a capture read).

Cost: one copy of every cached weight in the autocast dtype (about 115 MB for the paper's NAD in
bf16, 165 MB for ConvStack-L), held while the weight lives; :func:`enabled` turns the cache off (and
:func:`clear` drops it). Only the decoders' layers use it: the encoder's weights (1.2 GB for DINOv2-L
in fp32) are left to autocast.
"""

from __future__ import annotations

import contextlib
import weakref
from typing import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from surge_ops._autocast import AUTOCAST_DEVICE_TYPES

from . import gemm_grads


class _Cast:
    __slots__ = ("tensor", "source")

    def __init__(self, tensor: Tensor, source: tuple):
        self.tensor, self.source = tensor, source


class _Weight:
    """A cached weight: a weak reference to it, its device type and its casts by dtype."""

    __slots__ = ("ref", "device_type", "casts")

    def __init__(self, weight: Tensor):
        self.ref, self.device_type, self.casts = weakref.ref(weight), weight.device.type, {}


# by id(weight), for a lookup cheaper than a weak dictionary's (the entry checks it is still that
# weight, and goes when the weight does)
_weights: dict[int, _Weight] = {}
_state = {"enabled": True, "recording": None}
_TRACING_MODES = tuple(torch._C._TorchDispatchModeKey.__members__.values())  # fake, proxy, functional


def _source(weight: Tensor) -> tuple:
    """What a cast was made from: a weight changed in place has a new version, one given new storage
    (``module.to``, ``param.data = ...``) a new data pointer."""
    return weight._version, weight.data_ptr()


def _traced() -> bool:
    # a cast made while torch.compile, make_fx or a fake-tensor mode runs would be a traced value
    if torch.compiler.is_compiling():
        return True
    return torch._C._len_torch_dispatch_stack() > 0 and any(
        torch._C._get_dispatch_mode(key) is not None for key in _TRACING_MODES)


def _lookup(weight: Tensor) -> _Weight | None:
    entry = _weights.get(id(weight))
    return entry if entry is not None and entry.ref() is weight else None  # an id reused by a new tensor


def _new_entry(weight: Tensor) -> _Weight:
    key = id(weight)
    entry = _weights[key] = _Weight(weight)
    weakref.finalize(weight, _forget, key, entry).atexit = False
    return entry


def _forget(key: int, entry: _Weight) -> None:
    if _weights.get(key) is entry:
        del _weights[key]


def autocast_weight(weight: Tensor | None) -> Tensor | None:
    """``weight`` as autocast would cast it for a matmul: a cached copy in the autocast dtype when an
    autocast region is active on its device, the weight is an fp32 ``nn.Parameter`` and the cast would
    not be recorded by autograd; ``weight`` itself otherwise (autocast then casts it, as it always does)."""
    if (weight is None or not _state["enabled"] or weight.dtype != torch.float32
            or (weight.requires_grad and torch.is_grad_enabled()) or type(weight) is not nn.Parameter or _traced()):
        return weight  # (a computed weight, e.g. a parametrization's, is a new tensor each call: not cached)
    entry = _lookup(weight)
    if entry is None:
        if weight.device.type not in AUTOCAST_DEVICE_TYPES:
            return weight
        entry = _new_entry(weight)
    device = entry.device_type
    if not torch.is_autocast_enabled(device):
        return weight
    dtype = torch.get_autocast_dtype(device)
    if dtype == torch.float32:
        return weight
    cast, source = entry.casts.get(dtype), _source(weight)
    if cast is None:
        cast = entry.casts[dtype] = _Cast(_make_cast(weight, dtype), source)
    elif cast.source != source:
        _recast(cast, weight, source)
    recording = _state["recording"]
    if recording is not None:
        recording[id(cast)] = (entry, cast)
    return cast.tensor


def _make_cast(weight: Tensor, dtype: torch.dtype) -> Tensor:
    # a plain tensor even inside inference_mode, so that a later recast in place is allowed anywhere
    with torch.inference_mode(False), torch.no_grad():
        return weight.detach().to(dtype, copy=True)


def _recast(cast: _Cast, weight: Tensor, source: tuple) -> None:
    if cast.tensor.shape == weight.shape and cast.tensor.device == weight.device:
        with torch.no_grad():
            cast.tensor.copy_(weight)  # in place: a captured graph reading this tensor sees the new values
    else:
        cast.tensor = _make_cast(weight, cast.tensor.dtype)
    cast.source = source


@contextlib.contextmanager
def recording() -> Iterator[dict]:
    """Collects the casts handed out inside the block (what a CUDA graph captured there reads), for
    :func:`refresh`."""
    used: dict = {}
    previous, _state["recording"] = _state["recording"], used
    try:
        yield used
    finally:
        _state["recording"] = previous


def refresh(used: dict) -> None:
    """Recasts, in place, those of ``used`` (from :func:`recording`) whose weight changed since."""
    for entry, cast in used.values():
        weight = entry.ref()
        if weight is not None and cast.source != (source := _source(weight)):
            _recast(cast, weight, source)


@contextlib.contextmanager
def enabled(on: bool = True) -> Iterator[None]:
    """Turns the cache on or off inside the block (it is on by default); off, autocast casts every call."""
    previous = _state["enabled"]
    set_enabled(on)
    try:
        yield
    finally:
        _state["enabled"] = previous


def set_enabled(on: bool) -> None:
    """Turns the cache on or off for the process (:func:`enabled` does it for a block)."""
    if not isinstance(on, bool):
        raise TypeError(f"on must be a bool, got {on!r}")
    _state["enabled"] = on


def clear() -> None:
    """Drops every cached cast (their memory returns to torch's allocator)."""
    _weights.clear()


def cached_bytes(device: torch.device | str | None = None) -> int:
    """Bytes the cached casts hold (on ``device``, or on all devices)."""
    device = None if device is None else torch.device(device)
    return sum(c.tensor.nbytes for entry in list(_weights.values()) for c in entry.casts.values()
               if device is None or c.tensor.device == device)


def forget(*weights: Tensor | None) -> None:
    """Drops the cached casts of ``weights`` (None entries are skipped)."""
    for weight in weights:
        if weight is not None and _lookup(weight) is not None:
            del _weights[id(weight)]


class _CastsForgottenOnApply:
    """``module.to(...)``, ``.cuda()``, ``.half()``... give the parameters new storage: their casts
    go at once (not at the next call, which may never come: a model moved off a GPU would otherwise
    keep its casts there)."""

    def _apply(self, fn, recurse=True):
        forget(self.weight, self.bias)
        return super()._apply(fn, recurse)


class Linear(_CastsForgottenOnApply, nn.Linear):
    """``nn.Linear`` whose weight and bias come from :func:`autocast_weight` (same parameters and names);
    in a 16-bit autocast training step on a GPU its parameter gradients come out of fp32-result GEMMs
    (:mod:`surge.models.gemm_grads`)."""

    def forward(self, x: Tensor) -> Tensor:
        weight, bias = self.weight, self.bias
        if gemm_grads.applies(x, weight, bias):
            return gemm_grads.linear(x, weight, bias)
        return F.linear(x, autocast_weight(weight), autocast_weight(bias))


def _gemm_conv(x: Tensor, layer: nn.Module) -> bool:
    """Whether ``layer`` (a conv of this module) takes :func:`gemm_grads.conv` for ``x``."""
    return x.dim() == 4 and not isinstance(layer.padding, str) and gemm_grads.applies(x, layer.weight, layer.bias)


class Conv2d(_CastsForgottenOnApply, nn.Conv2d):
    """``nn.Conv2d`` whose weight and bias come from :func:`autocast_weight`; in a 16-bit autocast
    training step on a GPU its bias gradient comes out of a GEMM (:mod:`surge.models.gemm_grads`)."""

    def forward(self, x: Tensor) -> Tensor:
        if _gemm_conv(x, self):
            padding = self.padding
            if self.padding_mode != "zeros":
                x, padding = F.pad(x, self._reversed_padding_repeated_twice, mode=self.padding_mode), (0, 0)
            geometry = gemm_grads.ConvGeometry(self.stride, padding, self.dilation, False, (0, 0), self.groups)
            return gemm_grads.conv(x, self.weight, self.bias, geometry)
        return self._conv_forward(x, autocast_weight(self.weight), autocast_weight(self.bias))


class ConvTranspose2d(_CastsForgottenOnApply, nn.ConvTranspose2d):
    """``nn.ConvTranspose2d`` whose weight and bias come from :func:`autocast_weight` (and its bias
    gradient, as :class:`Conv2d`'s, from a GEMM in training)."""

    def forward(self, x: Tensor, output_size: list[int] | None = None) -> Tensor:
        output_padding = self._output_padding(x, output_size, self.stride, self.padding, self.kernel_size, 2,
                                              self.dilation)
        if _gemm_conv(x, self):
            geometry = gemm_grads.ConvGeometry(self.stride, self.padding, self.dilation, True, tuple(output_padding),
                                               self.groups)
            return gemm_grads.conv(x, self.weight, self.bias, geometry)
        return F.conv_transpose2d(x, autocast_weight(self.weight), autocast_weight(self.bias), self.stride,
                                  self.padding, output_padding, self.groups, self.dilation)
