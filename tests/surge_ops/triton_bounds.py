"""Bounds-checked Triton interpreter: every load and store a kernel makes, mask applied, must fall
inside the storage of one of the tensors that kernel was launched with. On a GPU an index past a
tensor is at best a silent wrong read and at worst an illegal address that kills the process; the
interpreter, which reads raw host memory, would not notice either. Run kernels under
``bounds_checked()`` with the tile configurations the GPU autotunes over, and an out-of-range index is
a test failure naming the access and the argument it came nearest to."""

from __future__ import annotations

import contextlib

import numpy as np
import torch


def interpreter_builder():
    """The interpreter's builder class, or None when kernels are not interpreted (a GPU run)."""
    from surge_ops._triton_math import INTERPRET

    if not INTERPRET:
        return None
    from triton.runtime.interpreter import InterpreterBuilder

    return InterpreterBuilder


class LaunchMemory:
    """The storages of the running kernel's tensor arguments, as (argument, start, bytes)."""

    def __init__(self):
        self.ranges: list[tuple[str, int, int]] = []

    def launched_with(self, names: list[str], values: list) -> None:
        self.ranges = []
        for name, value in zip(names, values):
            for t in _tensors(value):
                storage = t.untyped_storage()
                self.ranges.append((name, storage.data_ptr(), storage.nbytes()))

    def check(self, kind: str, ptrs, mask, element_size: int) -> None:
        addresses = ptrs.data[np.broadcast_to(mask.data, ptrs.data.shape).astype(bool)].astype(np.uint64)
        inside = np.zeros(addresses.shape, dtype=bool)
        for _, start, size in self.ranges:
            inside |= (addresses >= start) & (addresses + np.uint64(element_size) <= start + size)
        if not inside.all():
            outside = addresses[~inside]
            first = int(outside[0])
            name, start, size = min(self.ranges, key=lambda r: min(abs(first - r[1]), abs(first - r[1] - r[2])))
            where = (f"{start - first} bytes before the start of" if first < start
                     else f"{first - start - size} bytes past the end of")
            raise AssertionError(f"{kind} of {outside.size} element(s) outside every argument, the first "
                                 f"{where} {name!r} ({size} bytes)")


def _tensors(value):
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, (tuple, list)):
        for item in value:
            yield from _tensors(item)
    elif hasattr(value, "base") and isinstance(getattr(value, "base"), torch.Tensor):  # a tensor descriptor
        yield value.base


@contextlib.contextmanager
def bounds_checked():
    """Within the block, each interpreted kernel may only load and store inside its tensor arguments."""
    builder = interpreter_builder()
    assert builder is not None, "bounds_checked needs TRITON_INTERPRET=1"
    from triton.runtime.interpreter import GridExecutor

    memory = LaunchMemory()
    host_arguments = GridExecutor._init_args_hst
    load, store = builder.create_masked_load, builder.create_masked_store

    def recorded_arguments(self, args_dev, kwargs):
        args_hst, kwargs_hst = host_arguments(self, args_dev, kwargs)
        names = [*self.arg_names[: len(args_hst)], *kwargs_hst]
        memory.launched_with(names, [*args_hst, *kwargs_hst.values()])
        return args_hst, kwargs_hst

    def checked_load(self, ptrs, mask, other, *args, **kwargs):
        memory.check("load", ptrs, mask, np.dtype(_np_dtype(ptrs)).itemsize)
        return load(self, ptrs, mask, other, *args, **kwargs)

    def checked_store(self, ptrs, value, mask, *args, **kwargs):
        memory.check("store", ptrs, mask, value.data.dtype.itemsize)
        return store(self, ptrs, value, mask, *args, **kwargs)

    GridExecutor._init_args_hst = recorded_arguments
    builder.create_masked_load, builder.create_masked_store = checked_load, checked_store
    try:
        yield memory
    finally:
        GridExecutor._init_args_hst = host_arguments
        builder.create_masked_load, builder.create_masked_store = load, store


def _np_dtype(ptrs):
    from triton.runtime.interpreter import _get_np_dtype

    return _get_np_dtype(ptrs.get_element_ty())
