"""Bounds-checked Triton interpreter: every load and store a kernel makes, mask applied, must fall
inside the storage of one of the tensors it was handed. On a GPU an index past a tensor is at best a
silent wrong read and at worst an illegal address that kills the process; the interpreter, which
reads raw host memory, would not notice either. Run a kernel under ``bounds_checked`` with the tile
configurations the GPU autotunes over, and an out-of-range index is a test failure naming the access."""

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


class Memory:
    """The storages a bounds-checked kernel may touch: those given, and those ``tracking`` sees made."""

    def __init__(self, tensors: dict[str, torch.Tensor]):
        self.ranges: list[tuple[str, int, int]] = []
        for name, t in tensors.items():
            self.allow(name, t)

    def allow(self, name: str, t: torch.Tensor) -> None:
        storage = t.untyped_storage()
        self.ranges.append((name, storage.data_ptr(), storage.nbytes()))

    def tracking(self, make):
        """``make`` whose tensor results (or lists of them) are allowed as they are made."""
        def made(*args, **kwargs):
            result = make(*args, **kwargs)
            for t in result if isinstance(result, (list, tuple)) else [result]:
                if isinstance(t, torch.Tensor):
                    self.allow(f"{make.__name__}() result", t)
            return result
        return made

    def check(self, kind: str, ptrs, mask, element_size: int) -> None:
        addresses = ptrs.data[np.broadcast_to(mask.data, ptrs.data.shape).astype(bool)].astype(np.uint64)
        inside = np.zeros(addresses.shape, dtype=bool)
        for _, start, size in self.ranges:
            inside |= (addresses >= start) & (addresses + np.uint64(element_size) <= start + size)
        if not inside.all():
            outside = addresses[~inside]
            name, start, size = min(self.ranges, key=lambda r: abs(int(outside[0]) - r[1]))
            raise AssertionError(f"{kind} of {outside.size} element(s) outside every tensor, the first "
                                 f"{int(outside[0]) - start:+d} bytes from the start of {name!r} ({size} bytes)")


@contextlib.contextmanager
def bounds_checked(**tensors: torch.Tensor):
    """Within the block, interpreted loads and stores may only touch the storages of ``tensors`` and of
    what the yielded ``Memory`` is told about (``allow``, ``tracking``)."""
    builder = interpreter_builder()
    assert builder is not None, "bounds_checked needs TRITON_INTERPRET=1"
    memory = Memory(tensors)
    load, store = builder.create_masked_load, builder.create_masked_store

    def checked_load(self, ptrs, mask, other, *args):
        memory.check("load", ptrs, mask, np.dtype(_np_dtype(ptrs)).itemsize)
        return load(self, ptrs, mask, other, *args)

    def checked_store(self, ptrs, value, mask, *args):
        memory.check("store", ptrs, mask, value.data.dtype.itemsize)
        return store(self, ptrs, value, mask, *args)

    builder.create_masked_load, builder.create_masked_store = checked_load, checked_store
    try:
        yield memory
    finally:
        builder.create_masked_load, builder.create_masked_store = load, store


def _np_dtype(ptrs):
    from triton.runtime.interpreter import _get_np_dtype

    return _get_np_dtype(ptrs.get_element_ty())
