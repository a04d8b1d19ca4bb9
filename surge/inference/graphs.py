"""CUDA graphs for ``SurGe.infer``: each input signature is captured once and replayed after.

A NAD forward is hundreds of small kernels, each launched by Python (the surge_ops dispatch, the
module calls): at inference the GPU waits for its host (docs/performance.md). A CUDA graph records
those launches once and replays them with one call. This module holds the pieces that do not need a
GPU, so that they are tested on a CPU:

* :func:`graph_key`: what a capture depends on -- every input's shape, strides, dtype and device, plus
  the caller's settings (precision policy, encoder autocast). Equal keys replay one graph.
* :class:`GraphCache`: captured calls by key (least recently used first out), each capture tried once:
  a call that cannot be captured (a host sync, an op that refuses capture) runs eagerly from then on,
  with one warning naming the reason.
* :class:`CudaGraphCall` (a GPU capture) and :class:`EagerReplay` (the same contract run eagerly: the
  inputs copied into static buffers, the function run on them), the two ``capture`` strategies.

Why ``torch.cuda.CUDAGraph`` with static buffers and not ``torch.compile(mode="reduce-overhead")``:
a capture costs a few eager forwards (the warm-ups, which also run Triton's autotuning outside the
capture) where Inductor compiles for tens of seconds per model, policy and shape
(benchmarks/results/decoder_compiled_*); the graph replays our own CUDA kernels exactly as eager runs
them (no second code path to trust); the keys are ours, so a new shape is a visible capture and never
a silent recompile or a cudagraph-tree re-record; and one memory pool serves every capture.

Sharing that pool is safe here because replays never overlap and every replay's outputs are cloned
before the next one: a graph may reuse memory that another graph's intermediates or (already
copied) outputs used, never memory a later call still reads.
"""

from __future__ import annotations

import collections
import dataclasses
import time
import warnings
from typing import Any, Callable, Sequence

import torch
from torch import Tensor
from torch.utils._pytree import tree_map

import surge_ops

from ..models import weight_casts


@dataclasses.dataclass(frozen=True)
class GraphKey:
    inputs: tuple[tuple[tuple[int, ...], tuple[int, ...], torch.dtype, str], ...]
    settings: tuple


def graph_key(inputs: Sequence[Tensor], settings: tuple = ()) -> GraphKey:
    """The signature a capture is valid for: each input's (shape, strides, dtype, device), and ``settings``."""
    return GraphKey(tuple((tuple(t.shape), tuple(t.stride()), t.dtype, str(t.device)) for t in inputs), tuple(settings))


def _one_line(error: BaseException) -> str:
    return f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"


def _clone_outputs(outputs: Any) -> Any:
    return tree_map(lambda t: t.clone() if isinstance(t, Tensor) else t, outputs)


class EagerReplay:
    """The contract of a captured call, run eagerly: the inputs are copied into static buffers made at
    capture time and ``fn`` runs on those buffers. Any device; what CUDA graphs compute, minus the graph."""

    def __init__(self, fn: Callable, inputs: Sequence[Tensor]):
        self.fn = fn
        self.static_inputs = [t.clone() for t in inputs]

    def __call__(self, inputs: Sequence[Tensor]) -> Any:
        for static, new in zip(self.static_inputs, inputs, strict=True):
            static.copy_(new)
        return self.fn(*self.static_inputs)


class CudaGraphCall(EagerReplay):
    """``fn`` captured into a ``torch.cuda.CUDAGraph`` on static copies of ``inputs``: each call copies
    its inputs in, replays, and returns clones of the static outputs. ``warmup`` eager runs on a side
    stream come first (lazy initialisation, cuBLAS workspaces and Triton autotuning must not happen
    inside the capture; the decoder's weight casts are made there too, so the graph reads the cached
    casts, which each call refreshes first if their weight changed: ``surge.models.weight_casts``)."""

    def __init__(self, fn: Callable, inputs: Sequence[Tensor], pool=None, warmup: int = 2):
        super().__init__(fn, inputs)
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(warmup):
                fn(*self.static_inputs)
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph, pool=pool), weight_casts.recording() as self.casts_read:
            self.static_outputs = fn(*self.static_inputs)

    def __call__(self, inputs: Sequence[Tensor]) -> Any:
        for static, new in zip(self.static_inputs, inputs, strict=True):
            static.copy_(new)
        weight_casts.refresh(self.casts_read)  # the graph reads cached casts: weights changed since are recast in place
        self.graph.replay()
        return _clone_outputs(self.static_outputs)


def capture_cuda_graph(fn: Callable, inputs: Sequence[Tensor], pool) -> CudaGraphCall:
    return CudaGraphCall(fn, inputs, pool=pool)


def capture_eagerly(fn: Callable, inputs: Sequence[Tensor], pool) -> EagerReplay:
    return EagerReplay(fn, inputs)


def run_captured(cache: "GraphCache | None", fn: Callable, inputs: Sequence[Tensor], settings: tuple = ()) -> Any:
    """``fn(*inputs)``: through ``cache`` (``settings`` must tell ``fn`` apart from the cache's other
    functions), or eagerly when there is none."""
    return fn(*inputs) if cache is None else cache.run(fn, inputs, settings)


_EAGER = object()  # a key whose capture failed: run it eagerly


class GraphCache:
    """Captured calls by :func:`graph_key`, at most ``capacity`` (the least recently used goes first).

    ``capture(fn, inputs, pool)`` makes a replayable call: :func:`capture_cuda_graph` (the default, for
    ``devices=("cuda",)``) or :func:`capture_eagerly` (any device). ``device_time_only``: the capture
    (its warm-ups included) runs inside ``surge_ops.device_time_only()``, so the surge_ops backends a graph
    records are those with the least device time, whatever their host time per launch (paid once, at
    capture: the TMA main loop on Hopper); False keeps the eager choice. Not thread-safe: one cache per
    model, used by one thread at a time. ``captures``, ``replays``, ``failures`` and ``eager_choice``
    (captures that fell back to the eager choice of backends) say what happened.
    """

    def __init__(self, capture: Callable = capture_cuda_graph, capacity: int = 16, devices: Sequence[str] = ("cuda",),
                 device_time_only: bool = True):
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be an int >= 1, got {capacity!r}")
        if not isinstance(device_time_only, bool):
            raise TypeError(f"device_time_only must be a bool, got {device_time_only!r}")
        self.capture = capture
        self.capacity = capacity
        self.devices = tuple(devices)
        self.device_time_only = device_time_only
        self._entries: collections.OrderedDict[GraphKey, Any] = collections.OrderedDict()
        self._pool = None
        self.captures = 0
        self.replays = 0
        self.failures: dict[GraphKey, str] = {}
        self.eager_choice: dict[GraphKey, str] = {}  # captured with the eager choice: why the device-time one failed
        self.capture_seconds: dict[GraphKey, float] = {}

    def supports(self, device: torch.device) -> bool:
        return torch.device(device).type in self.devices

    def keys(self) -> list[GraphKey]:
        return list(self._entries)

    def clear(self) -> None:
        """Drops every capture (their memory returns to torch's allocator once nothing else holds it)."""
        self._entries.clear()
        self._pool = None

    def run(self, fn: Callable, inputs: Sequence[Tensor], settings: tuple = ()) -> Any:
        """``fn(*inputs)``, through the capture for this signature (made on the first call). The key is
        the inputs' signature and ``settings``, so ``settings`` must name ``fn`` among the functions
        that share the cache (and anything else the capture depends on)."""
        key = graph_key(inputs, settings)
        entry = self._entries.get(key)
        if entry is None:
            entry = self._capture(key, fn, inputs)
        else:
            self._entries.move_to_end(key)
        if entry is _EAGER:
            return fn(*inputs)
        self.replays += 1
        return entry(inputs)

    def _capture(self, key: GraphKey, fn: Callable, inputs: Sequence[Tensor]) -> Any:
        if self._pool is None and "cuda" in self.devices and torch.cuda.is_available():
            self._pool = torch.cuda.graph_pool_handle()
        start = time.perf_counter()
        shapes = [s[0] for s in key.inputs]
        entry, errors = _EAGER, []
        # the device-time backends may be what cannot be captured: the eager choice is the second try
        for device_time in (True, False) if self.device_time_only else (False,):
            try:
                with surge_ops.device_time_only(device_time):
                    entry = self.capture(fn, inputs, self._pool)
                break
            except Exception as error:  # noqa: BLE001 -- whatever refuses capture still runs, eagerly
                errors.append(_one_line(error))
                if device_time:
                    warnings.warn(f"CUDA graph capture with backends chosen by device time failed for inputs "
                                  f"{shapes}: {errors[-1]}; capturing with the eager choice", RuntimeWarning,
                                  stacklevel=3)
        if entry is _EAGER:
            self.failures[key] = errors[-1]
            warnings.warn(f"CUDA graph capture failed for inputs {shapes}: {errors[-1]}; "
                          "this input signature runs eagerly", RuntimeWarning, stacklevel=3)
        else:
            if errors:
                self.eager_choice[key] = errors[0]
            self.captures += 1
            self.capture_seconds[key] = time.perf_counter() - start
        self._entries[key] = entry
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)
        return entry

    def __deepcopy__(self, memo) -> "GraphCache":
        # captures belong to the original's tensors
        return GraphCache(self.capture, self.capacity, self.devices, self.device_time_only)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.update(_entries=collections.OrderedDict(), _pool=None, failures={}, eager_choice={}, capture_seconds={})
        return state
