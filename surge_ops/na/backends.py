"""The backends every neighborhood-attention op (``na1d``, ``na2d``, ``na3d``) shares: the torch reference,
the natten delegation, and the adapters that place the 2-D kernels and the kernels not written yet.

Two call shapes reach a backend (``unsupported`` takes the arguments of ``forward``):

* the plain case, ``na2d`` with stride 1 and no additional keys/values, which the 2-D kernels run:
  ``forward(q, k, v, nb, scale) -> (out, lse)`` and
  ``backward(grad_out, q, k, v, out, lse, nb, scale) -> (dq, dk, dv)``, ``nb`` a
  :class:`~surge_ops._checks.Neighborhood` (inside the ``surge_ops::na2d_*`` custom ops);
* every other call (any rank, stride, additional keys/values): the same with a
  :class:`~surge_ops._checks.Window` for ``nb`` and the additional keys and values appended,
  ``forward(q, k, v, window, scale, extra_keys, extra_values)`` and
  ``backward(grad_out, q, k, v, out, lse, window, scale, extra_keys, extra_values) -> (dq, dk, dv,
  d extra_keys, d extra_values)`` (inside ``surge_ops::na_*``; ``n = 0`` extra tokens when none).

A delegating backend (natten) has ``delegate`` instead (``forward`` / ``backward`` None) and is called as
it is, outside our custom ops; the interface is ``surge_ops._backend``.
"""

from __future__ import annotations

import importlib.util
import warnings

import torch

from .._backend import Backend
from .._checks import Neighborhood, Window
from .._dispatch import cached
from .reference import na_reference, na_reference_backward

NATTEN_DTYPES = (torch.float32, torch.bfloat16, torch.float16)
KERNEL_NAMES = {"cuda": "the CUDA kernels", "triton": "the Triton kernels"}


class TorchBackend(Backend):
    """The reference (``reference.py``): every rank, stride, dilation, causal axis and additional token."""

    name = "torch"

    def forward(self, q, k, v, nb: Neighborhood | Window, scale: float, extra_keys=None, extra_values=None):
        return na_reference(q, k, v, Window.of(nb), scale, extra_keys, extra_values)

    def backward(self, grad_out, q, k, v, out, lse, nb: Neighborhood | Window, scale: float, extra_keys=None,
                 extra_values=None):
        return na_reference_backward(grad_out, q, k, v, Window.of(nb), scale, extra_keys, extra_values)


def plain_only(name: str, window: Window, extra_keys) -> str:
    """Why a 2-D kernel backend does not take a call that is not the plain case."""
    what = []
    if len(window.kernel_size) != 2:
        what.append(f"rank {len(window.kernel_size)}")
    if any(s != 1 for s in window.stride):
        what.append(f"stride {window.stride}")
    if extra_keys is not None and extra_keys.shape[1] > 0:
        what.append(f"{extra_keys.shape[1]} additional keys/values")
    return (f"{KERNEL_NAMES.get(name, name)} run na2d with stride 1 and no additional keys/values only "
            f"(this call has {', '.join(what) or 'a window they do not take'}); the torch reference runs it")


class PlainKernel(Backend):
    """A 2-D kernel backend (``na2d/cuda.py``, ``na2d/triton.py``, ``Na2dBackend``) in na2d's dispatcher:
    the plain case goes to it unchanged (its methods bound as they are, so dispatch costs no extra call
    but ``unsupported``'s). Any other call goes to ``general`` (the same backend's general kernels, a
    ``NaBackend``: ``na/triton.py``, ``na2d/cuda.py``'s stride form) where there is one, which answers
    ``unsupported`` and ``auto_refusal`` for it, else it is refused, saying why."""

    def __init__(self, kernel, general=None):
        self.kernel, self.general = kernel, general
        self.name = kernel.name
        self.unavailable = kernel.unavailable
        self.host_time = getattr(kernel, "host_time", None)
        self.auto_refusal = kernel.auto_refusal if general is None else self._auto_refusal
        self.forward = kernel.forward if general is None else self._forward
        self.backward = kernel.backward if general is None else self._backward

    def unsupported(self, q, k, v, nb, scale, extra_keys=None, extra_values=None) -> str | None:
        if type(nb) is not Neighborhood:
            if self.general is not None:
                return self.general.unsupported(q, k, v, nb, scale, extra_keys, extra_values)
            return plain_only(self.name, nb, extra_keys)
        return self.kernel.unsupported(q, k, v, nb, scale)

    def _auto_refusal(self, q, k, v, nb, *rest) -> str | None:
        if type(nb) is Neighborhood:
            return self.kernel.auto_refusal(q, k, v, nb, *rest)
        return self.general.auto_refusal(q, k, v, nb, *rest)

    def _forward(self, q, k, v, nb, scale, *extra):
        if type(nb) is Neighborhood:
            return self.kernel.forward(q, k, v, nb, scale)
        return self.general.forward(q, k, v, nb, scale, *extra)

    def _backward(self, grad_out, q, k, v, out, lse, nb, scale, *extra):
        if type(nb) is Neighborhood:
            return self.kernel.backward(grad_out, q, k, v, out, lse, nb, scale)
        return self.general.backward(grad_out, q, k, v, out, lse, nb, scale, *extra)


class NotYet(Backend):
    """A kernel backend of an op it has no kernel for yet: listed (``surge_ops.backends()`` says so) and
    never run."""

    def __init__(self, name: str, op: str):
        self.name = name
        self.reason = f"{KERNEL_NAMES.get(name, name)} have no {op} yet: the torch reference runs every {op} call"

    def unavailable(self) -> str | None:
        return self.reason

    def unsupported(self, *args) -> str | None:
        return self.reason


@cached
def _natten_missing() -> str | None:
    if importlib.util.find_spec("natten") is None:
        return "natten is not installed (pip install natten)"
    return None


def natten_backends(q, k, v) -> list[str]:
    """natten's own backends that can run this call, most preferred first (``"flex-fna"`` is torch's
    flex attention, run eagerly; the others are natten's compiled kernels)."""
    from natten.backends import get_compatible_backends

    return get_compatible_backends(q, k, v, torch_compile=False)


class NattenBackend(Backend):
    """Delegates to ``natten.na1d`` / ``na2d`` / ``na3d`` (natten's own fastest backend for the device,
    its own autograd), passing every NATTEN argument of the call through.

    It is called directly rather than through our custom op: natten registers its own ops, and its
    autograd would not run inside ours.

    Automatic selection skips it where natten has no compiled kernel for the call (always on the CPU)
    and would run torch's flex attention eagerly: that materialises the N x N scores, is about 75x
    slower than the torch reference at 128^2 on a CPU, and spreads one non-finite value to every
    query of its (batch, head), where the reference keeps it in the windows that hold it.
    """

    name = "natten"
    # natten without its compiled library runs torch's flex attention eagerly, which materialises the
    # N x N scores (out of memory on an 80 GB card at the NAD's 512^2 stage). Compiling it is natten's
    # fastest path there, but natten makes it opt-in (natten.allow_flex_compile, with a warning about
    # correctness); callers that opt in pass NATTEN's torch_compile=True with the call (the benchmarks:
    # harness.natten_torch_compile), which reaches natten through ``options``.

    def unavailable(self) -> str | None:
        return _natten_missing()

    def unsupported(self, q, k, v, nb, scale, extra_keys=None, extra_values=None) -> str | None:
        tensors = (q, k, v) if extra_keys is None else (q, k, v, extra_keys, extra_values)
        if q.device.type == "cpu" and torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
            return "natten has no backward pass on the CPU"
        if q.dtype not in NATTEN_DTYPES:
            return f"natten runs float32, bfloat16 and float16 only, got {q.dtype}"
        if scale == 0.0:
            return "natten reads scale=0.0 as its default head_dim ** -0.5 (it tests `scale or ...`)"
        if not natten_backends(q, k, v):
            return "natten has no backend for this call (device, dtype or head dim)"
        return None

    def auto_refusal(self, q, k, v, *args) -> str | None:
        if natten_backends(q, k, v)[0] == "flex-fna":
            return ("natten would run torch's flex attention eagerly here (N x N scores, non-finite values "
                    "spread over the whole head); it runs only when backend='natten' is requested")
        return None

    def delegate(self, q, k, v, nb: Neighborhood | Window, scale: float, extra_keys=None, extra_values=None, *,
                 return_lse: bool = False, options: dict | None = None):
        """natten's ``na{rank}d`` on this call; ``options`` are the NATTEN keywords the caller gave
        (tile shapes, schedule, ``torch_compile``, natten's own ``backend``, ...), passed as given."""
        import natten

        kwargs = dict(kernel_size=nb.kernel_size, dilation=nb.dilation, is_causal=nb.is_causal, scale=scale)
        if type(nb) is Window and nb.stride != (1,) * len(nb.stride):
            kwargs["stride"] = nb.stride
        if extra_keys is not None and extra_keys.shape[1] > 0:
            kwargs.update(additional_keys=extra_keys, additional_values=extra_values)
        if return_lse:
            kwargs["return_lse"] = True
        kwargs.update(options or {})
        function = {1: natten.na1d, 2: natten.na2d, 3: natten.na3d}[len(nb.kernel_size)]
        with warnings.catch_warnings():
            # natten's CPU path goes through torch's eager flex attention, which warns on every call.
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("ignore", FutureWarning)
            return function(q, k, v, **kwargs)
