"""Triton kernels launched again without Triton's per-call re-derivation.

Every call of a ``@triton.jit`` kernel (and of ``@triton.autotune`` around one) binds its arguments to
the signature, specializes each of them (dtype, 16-byte alignment, int divisibility), hashes that
into a cache key, looks the autotuned config up and rebuilds the argument dicts its hooks read. Our
kernels take 20-50 arguments (four tensors' strides, shapes, constexprs), so that is tens of
microseconds of host time a launch where the C launcher itself takes a few; an eager NAD forward
makes ~30 such launches, each with the arguments of the call before it.

``cached_launch(kernel)`` wraps a kernel so that ``kernel[grid](*args, **kwargs)`` goes through
Triton's own path the first time it sees a call's *signature* and, after that, hands the compiled
kernel Triton chose (and the config the autotuner chose) straight to its launcher, with the same
arguments in the same order. The signature is finer than anything Triton specializes on: every int's
exact value, each tensor's dtype and 16-byte alignment, each tensor descriptor's dtype, alignment,
shape, strides and block, every keyword argument, the current device. So a hit runs exactly what
Triton's path would have run; an argument of any other type (a tuple, a constexpr object) sends the
call down Triton's path. The config's ``pre_hook`` and a callable grid still run on every call, with
the arguments Triton gives them.

``SURGE_TRITON_LAUNCH=triton`` in the environment, or ``launch_path("triton")``, sends every call down
Triton's path (benchmarks compare the two). Under ``TRITON_INTERPRET=1`` nothing is compiled:
``cached_launch`` returns the kernel as it is.
"""

from __future__ import annotations

import contextlib
import functools
import os

import torch

PATHS = ("cached", "triton")
MAX_SIGNATURES = 1024  # per kernel; a process that exceeds it starts the cache over

_path = os.environ.get("SURGE_TRITON_LAUNCH", "cached")
if _path not in PATHS:
    raise ValueError(f"SURGE_TRITON_LAUNCH must be one of {PATHS}, got {_path!r}")


def current_path() -> str:
    return _path


@contextlib.contextmanager
def launch_path(path: str):
    """Inside it every cached launcher takes ``path``: "cached" (the default) or "triton" (Triton's own)."""
    global _path
    if path not in PATHS:
        raise ValueError(f"path must be one of {PATHS}, got {path!r}")
    saved, _path = _path, path
    try:
        yield
    finally:
        _path = saved


def _descriptor_type():
    try:
        from triton.tools.tensor_descriptor import TensorDescriptor
    except ImportError:
        return None
    return TensorDescriptor


class _Uncacheable(Exception):
    pass


_PLAIN = frozenset((int, bool, str, type(None)))  # keyed by value (and, beside it, by type: True == 1)


def _argument_key(a, descriptor_type):
    if isinstance(a, torch.Tensor):
        return a.dtype, a.data_ptr() % 16 == 0
    if type(a) is float:
        return float
    if type(a) is descriptor_type:
        base = a.base
        return (base.dtype, base.data_ptr() % 16 == 0, tuple(a.shape), tuple(a.strides), tuple(a.block_shape),
                getattr(a, "padding", None), getattr(a, "round_f32_to_tf32", None))
    raise _Uncacheable(type(a))


@functools.cache
def _constant_types():
    import triton.language as tl

    return frozenset((*_PLAIN, float, tl.dtype))


def signature(args: tuple, kwargs: dict, descriptor_type) -> tuple:
    """What a call's compiled kernel and config can depend on (raises _Uncacheable for other types).
    Keyword arguments (constexprs, launch options) become part of the cached argument list, so they
    are keyed by value and may only be constants: a tensor or another object there is not cached."""
    tensor = torch.Tensor  # the common case inline: a call passes ~10 tensors and ~30 ints
    values = tuple([a if (kind := type(a)) in _PLAIN else (a.dtype, a.data_ptr() % 16 == 0) if kind is tensor
                    else _argument_key(a, descriptor_type) for a in args])
    kinds = tuple(map(type, kwargs.values()))
    if not _constant_types().issuperset(kinds):
        raise _Uncacheable(kinds)
    return tuple(map(type, args)), values, tuple(kwargs.items()), kinds


class _Launch:
    """A signature's compiled kernel and the constants that complete its argument list."""

    __slots__ = ("kernel", "tail", "config_kwargs", "pre_hook")

    def __init__(self, kernel, tail, config_kwargs, pre_hook):
        self.kernel, self.tail, self.config_kwargs, self.pre_hook = kernel, tail, config_kwargs, pre_hook


class CachedLauncher:
    """``kernel[grid](*args, **kwargs)`` as Triton's, launching the compiled kernel directly after a
    signature's first call. Attribute reads reach the wrapped kernel (``configs``, ``cache``,
    ``best_config``); assigning ``configs`` or ``cache`` forwards and forgets what was cached."""

    def __init__(self, kernel, jit):
        from triton import knobs
        from triton.runtime.autotuner import Autotuner
        from triton.runtime.driver import driver

        object.__setattr__(self, "_state", dict(
            kernel=kernel, names=tuple(jit.arg_names), launches={}, knobs=knobs, driver=driver,
            autotuned=isinstance(kernel, Autotuner),
            defaults={p.name: p.default for p in jit.params if p.has_default},
            descriptor_type=_descriptor_type(),
        ))

    def __getattr__(self, name):
        return getattr(self._state["kernel"], name)

    def __setattr__(self, name, value):
        setattr(self._state["kernel"], name, value)
        self.forget()

    def forget(self) -> None:
        """Drop the cached launches: the next call of every signature goes through Triton's path."""
        self._state["launches"].clear()

    def __getitem__(self, grid):
        return lambda *args, **kwargs: self.run(grid, args, kwargs)

    def run(self, grid, args: tuple, kwargs: dict):
        state = self._state
        if _path != "cached":
            return state["kernel"][grid](*args, **kwargs)
        driver = state["driver"].active
        device = driver.get_current_device()
        try:
            key = (device, signature(args, kwargs, state["descriptor_type"]))
            launch = state["launches"].get(key)
        except _Uncacheable:  # an argument of a type we do not key on
            return state["kernel"][grid](*args, **kwargs)
        if launch is None:
            return self._first_call(key, grid, args, kwargs)
        values = args + launch.tail
        if launch.pre_hook is not None:
            launch.pre_hook({**dict(zip(state["names"], args)), **kwargs, **launch.config_kwargs})
        if callable(grid):
            grid = grid(dict(zip(state["names"], values)))
        x, y, z = (*grid, 1, 1)[:3]
        stream = driver.get_current_stream(device)
        kernel, knobs = launch.kernel, state["knobs"]
        kernel.run(x, y, z, stream, kernel.function, kernel.packed_metadata,
                   kernel.launch_metadata(grid, stream, *values), knobs.runtime.launch_enter_hook,
                   knobs.runtime.launch_exit_hook, *values)
        return kernel

    def _first_call(self, key, grid, args, kwargs):
        state = self._state
        kernel = state["kernel"][grid](*args, **kwargs)  # Triton's path: autotunes, compiles, launches
        if kernel is None:
            return kernel
        kernel = kernel.result() if hasattr(kernel, "result") else kernel
        config = state["kernel"].best_config if state["autotuned"] else None
        config_kwargs = config.all_kwargs() if config is not None else {}
        constants = {**state["defaults"], **kwargs, **config_kwargs}
        rest = state["names"][len(args):]
        if not all(name in constants for name in rest):
            return kernel
        launches = state["launches"]
        if len(launches) >= MAX_SIGNATURES:
            launches.clear()
        launches[key] = _Launch(kernel, tuple(constants[name] for name in rest), config_kwargs,
                                config.pre_hook if config is not None else None)
        return kernel


def cached_launch(kernel):
    """``kernel`` (``@triton.jit``, or ``@triton.autotune`` around one) behind a :class:`CachedLauncher`;
    unchanged under the interpreter, or when it is wrapped some other way."""
    from triton.runtime.jit import JITFunction

    if isinstance(kernel, CachedLauncher):
        return kernel
    jit = kernel if isinstance(kernel, JITFunction) else getattr(kernel, "fn", None)  # an autotuner's kernel
    if not isinstance(jit, JITFunction):
        return kernel
    return CachedLauncher(kernel, jit)
