"""Backend selection shared by every op.

Each op owns a :class:`Dispatcher` and registers its backends on it in order of preference, each
imported by name in the op's module (``from . import cuda, triton``: a kernel module imports
without its toolchain and says what is missing through ``unavailable()``). The backend interface is
``surge_ops._backend`` (a typed protocol per op kind, and the base ``Backend`` with the defaults).
A backend answers two questions with ``None`` (yes) or a reason (no):

* ``unavailable()``: can it run on this machine at all (extension built, package installed)?
* ``unsupported(*args)``: can it run *this* call (dtype, head dim, device, causal, ...)?

``backend=None`` takes the first backend that says yes to both and to ``auto_refusal(*args)`` (a
reason it should run only when asked for by name, such as a CPU interpreter). A reason that is only the
backend's host time per call is a :class:`HostTimeRefusal`: inside :func:`device_time_only` (calls that
are captured into a CUDA graph and replayed, where host time is paid once) it does not count. An explicit backend that is
unavailable raises :class:`BackendUnavailableError` with its reason; an explicit backend that is
available but does not support the call falls back to the most preferred one that does, with a
warning naming the reason, so a fallback is never silent. Set ``SURGE_OPS_LOG_DISPATCH=1`` to log every choice.
"""

from __future__ import annotations

import contextlib
import logging
import os
import warnings
from typing import Callable, Generic, Sequence, TypeVar

import torch

from ._backend import OPTIONAL, REQUIRED, Backend as _Defaults, BackendProtocol

logger = logging.getLogger("surge_ops")
B = TypeVar("B", bound=BackendProtocol)


class BackendUnavailableError(RuntimeError):
    """The requested backend cannot run on this machine (or for this call)."""


class HostTimeRefusal(str):
    """An ``auto_refusal`` reason that is the backend's host time alone (its device time is the
    shorter): automatic selection honours it except inside :func:`device_time_only`."""


# A module global, not a context variable: torch.compile guards on a global it reads while tracing a
# dispatch, where a ContextVar lookup would break its graph. Captures run on one thread at a time.
_device_time_only = False


@contextlib.contextmanager
def device_time_only(enabled: bool = True):
    """Within the block, ``backend=None`` ranks backends by device time alone: reasons that are only host
    time (:class:`HostTimeRefusal`, such as the TMA main loop's tensor descriptors) do not count. For
    work that is captured and replayed (``torch.cuda.graph``; ``SurGe.infer`` with ``cuda_graphs``): run the
    warm-up calls inside it too, so that the backends the capture records are the ones already
    initialised and autotuned. Not thread-safe: one capturing thread at a time. ``enabled=False``
    restores the normal ranking inside an enclosing block."""
    global _device_time_only
    if not isinstance(enabled, bool):
        raise TypeError(f"device_time_only: enabled must be a bool, got {enabled!r}")
    previous, _device_time_only = _device_time_only, enabled
    try:
        yield
    finally:
        _device_time_only = previous


class Dispatcher(Generic[B]):
    def __init__(self, op: str, aliases: Sequence[str] = ()):
        self.op = op
        self.aliases = tuple(aliases)  # other names the op accepts for a backend (shown when a name is unknown)
        self._backends: dict[str, B] = {}

    def register(self, backend: B) -> B:
        """Adds ``backend`` (least preferred so far). It must have the protocol's ``name``,
        ``unavailable`` and ``unsupported``; the optional members it leaves out (``auto_refusal``,
        ``forward``, ``backward``, ``delegate``: a stub's) are set to ``surge_ops._backend.Backend``'s
        defaults here, once, so that no call probes for them."""
        missing = [member for member in REQUIRED if not hasattr(backend, member)]
        if missing:
            raise TypeError(f"{self.op}: backend {backend!r} has no {', '.join(missing)} (surge_ops._backend)")
        if backend.name in self._backends:
            raise ValueError(f"{self.op}: backend {backend.name!r} registered twice")
        for member in OPTIONAL:
            if not hasattr(backend, member):
                setattr(backend, member, getattr(_Defaults(), member))
        self._backends[backend.name] = backend
        return backend

    @property
    def names(self) -> list[str]:
        return list(self._backends)

    def get(self, name: str) -> B:
        try:
            return self._backends[name]
        except KeyError:
            raise ValueError(
                f"{self.op}: unknown backend={name!r}; choose one of {self.names + list(self.aliases)} or None"
            ) from None

    def reference(self, requested: str | None) -> B:
        """The ``torch`` reference, once ``requested`` is known to name a backend: what an empty batch
        runs whatever was asked for (nothing to compute, and the kernels cannot launch an empty grid)."""
        if requested is not None:
            self.get(requested)
        return self.get("torch")

    def availability(self) -> dict[str, str | None]:
        """Backend name -> None if it can run on this machine, else the reason it cannot."""
        return {name: b.unavailable() for name, b in self._backends.items()}

    def explain(self, *args, **kwargs) -> dict[str, str | None]:
        """Backend name -> None if it would run this call, else why it would be skipped."""
        return {name: _refusal(b, args, kwargs) for name, b in self._backends.items()}

    def select(self, requested: str | None, *args, stacklevel: int = 3, **kwargs) -> B:
        if requested is not None:
            chosen = self.get(requested)
            reason = chosen.unavailable()
            if reason is not None:
                raise BackendUnavailableError(f"{self.op}: backend={requested!r} is unavailable: {reason}")
            reason = chosen.unsupported(*args, **kwargs)
            if reason is None:
                _log(self.op, chosen.name, "requested")
                return chosen
            fallback = self._first([n for n in self.names if n != requested], args, kwargs)
            if fallback is None:
                raise BackendUnavailableError(f"{self.op}: backend={requested!r} cannot run this call: {reason}")
            warnings.warn(
                f"{self.op}: backend={requested!r} cannot run this call ({reason}); "
                f"falling back to {fallback.name!r}",
                RuntimeWarning,
                stacklevel=stacklevel,
            )
            return fallback
        chosen = self._first(self.names, args, kwargs)
        if chosen is None:
            reasons = "; ".join(f"{n}: {r}" for n, r in self.explain(*args, **kwargs).items())
            raise BackendUnavailableError(f"{self.op}: no backend can run this call ({reasons})")
        _log(self.op, chosen.name, "auto")
        return chosen

    def select_alias(self, alias: str, names: Sequence[str], *args, automatic: bool = True,
                     stacklevel: int = 3) -> B:
        """For a name that stands for some of ours (NATTEN's backend names): the first of ``names`` that
        runs this call (``automatic``: as ``backend=None`` would take it, else as an explicit request
        would); where none does, what ``backend=None`` picks, with a warning naming why."""
        reasons = {}
        for name in names:
            backend = self._backends.get(name)
            if backend is None:
                continue
            reason = _refusal(backend, args, {}) if automatic else backend.unavailable() or backend.unsupported(*args)
            if reason is None:
                _log(self.op, name, f"for {alias!r}")
                return backend
            reasons[name] = reason
        fallback = self._first(self.names, args, {})
        if fallback is None:
            why = "; ".join(f"{n}: {r}" for n, r in self.explain(*args).items())
            raise BackendUnavailableError(f"{self.op}: no backend can run this call ({why})")
        why = "; ".join(f"{n}: {r}" for n, r in reasons.items()) or "none is registered"
        warnings.warn(f"{self.op}: backend={alias!r} maps to {' or '.join(map(repr, names))}, which cannot run "
                      f"this call ({why}); falling back to {fallback.name!r}", RuntimeWarning, stacklevel=stacklevel)
        return fallback

    def _first(self, names: Sequence[str], args, kwargs) -> B | None:
        for name in names:
            backend = self._backends[name]
            if _refusal(backend, args, kwargs) is None:
                return backend
        return None


def _refusal(backend: BackendProtocol, args, kwargs) -> str | None:
    """Why automatic selection skips ``backend`` for this call (an explicit request checks only
    ``unavailable`` and ``unsupported``)."""
    reason = backend.unavailable()
    if reason is None and not _device_time_only:
        reason = backend.host_time  # known before the call's own checks, which cost host time themselves
    reason = reason or backend.unsupported(*args, **kwargs)
    if reason is not None:
        return reason
    reason = backend.auto_refusal(*args, **kwargs)
    return None if _device_time_only and isinstance(reason, HostTimeRefusal) else reason


def _log(op: str, name: str, how: str) -> None:
    if torch.compiler.is_compiling():
        return  # the choice was logged when the eager call first made it; dynamo cannot trace logging
    level = logging.INFO if os.environ.get("SURGE_OPS_LOG_DISPATCH") else logging.DEBUG
    logger.log(level, "%s: backend %r (%s)", op, name, how)


def cached(fn: Callable[[], str | None]) -> Callable[[], str | None]:
    """Machine-level availability never changes within a process: compute it once."""
    result: list[str | None] = []

    def wrapper() -> str | None:
        if not result:
            result.append(fn())
        return result[0]

    return wrapper


def _mode_probes():
    """torch's (private) probes for transforms and modes; None if this torch lacks one, and then
    every call takes the custom op, which is always correct."""
    names = ("_are_functorch_transforms_active", "_is_torch_function_mode_enabled", "_len_torch_dispatch_stack")
    probes = tuple(getattr(torch._C, name, None) for name in names)
    return None if any(p is None for p in probes) else probes


_MODE_PROBES = _mode_probes()
_PLAIN_TYPES = (torch.Tensor, torch.nn.Parameter)


def plain_eager(*tensors: torch.Tensor) -> bool:
    """True when a call may bypass its custom op and run the chosen backend directly.

    The custom ops exist for torch.compile and fake-tensor tracing; in plain eager mode they only add
    host time, which the NAD pays in each of its attention blocks. Measured on a CPU host by
    ``benchmarks/bench_dispatch.py --stub``: torch's custom-op autograd costs about 20 us a call more
    than an ``autograd.Function``, and the custom op about 10 us more than no wrapper at inference.
    "Plain" means: not compiling, no functorch transform, no torch-function or dispatch mode, and
    only ordinary tensors or ``nn.Parameter``s (a module's LayerNorm weights; no subclass behaviour). Autograd then goes through the op's eager ``autograd.Function``, whose
    backward calls the same backend as the custom op's.
    """
    if _MODE_PROBES is None or torch.compiler.is_compiling():
        return False
    functorch_active, function_mode, dispatch_stack = _MODE_PROBES
    if functorch_active() or function_mode() or dispatch_stack() > 0:
        return False
    return all(type(t) in _PLAIN_TYPES for t in tensors)


def records_grad(*tensors: torch.Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


# Order of the kernel backends for backend=None: the CUDA kernels pass their GPU test suite
# (tests/surge_ops/test_*_cuda.py) and are faster than the Triton ones at every NAD stage shape on an
# H100 (benchmarks/results/bench_na2d_*, pgm_*); Triton covers what they refuse. ``triton_tma`` (the
# Triton kernels on their Hopper TMA main loop: na2d, the fused core, nad_block) takes about half the
# CUDA kernels' device time and more host time: automatic selection takes it inside device_time_only.
# Each op registers its kernel modules' ``BACKEND``s in this order.
KERNEL_PREFERENCE = ("cuda", "triton")
