"""The ``torch`` (reference) and ``natten`` backends of ``na2d``.

A kernel backend of na2d has ``unavailable()``, ``unsupported(q, k, v, nb, scale)``,
``forward(q, k, v, nb, scale) -> (out, lse)`` and
``backward(grad_out, q, k, v, out, lse, nb, scale) -> (dq, dk, dv)``; they run inside the
``surge_ops::na2d_forward`` / ``na2d_backward`` custom ops. A delegating backend has ``delegate``
instead and is called as it is.
"""

from __future__ import annotations

import importlib.util
import warnings

import torch

from .._checks import Neighborhood
from .._dispatch import cached
from .reference import na2d_reference, na2d_reference_backward

NATTEN_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


class TorchBackend:
    name = "torch"

    def unavailable(self) -> str | None:
        return None

    def unsupported(self, q, k, v, nb, scale) -> str | None:
        return None

    def forward(self, q, k, v, nb: Neighborhood, scale: float):
        return na2d_reference(q, k, v, nb, scale)

    def backward(self, grad_out, q, k, v, out, lse, nb: Neighborhood, scale: float):
        return na2d_reference_backward(grad_out, q, k, v, nb, scale)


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


class NattenBackend:
    """Delegates to ``natten.na2d`` (natten's own fastest backend for the device, its own autograd).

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
    # correctness); callers that opt in (the benchmarks) set this to pass torch_compile=True for the
    # 16-bit inputs natten compiles.
    compile_flex = False

    def unavailable(self) -> str | None:
        return _natten_missing()

    def unsupported(self, q, k, v, nb, scale) -> str | None:
        if q.device.type == "cpu" and torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, v)):
            return "natten has no backward pass on the CPU"
        if q.dtype not in NATTEN_DTYPES:
            return f"natten runs float32, bfloat16 and float16 only, got {q.dtype}"
        if not natten_backends(q, k, v):
            return "natten has no backend for this call (device, dtype or head dim)"
        return None

    def auto_refusal(self, q, k, v, nb, scale) -> str | None:
        if natten_backends(q, k, v)[0] == "flex-fna":
            return ("natten would run torch's flex attention eagerly here (N x N scores, non-finite values "
                    "spread over the whole head); it runs only when backend='natten' is requested")
        return None

    def delegate(self, q, k, v, nb: Neighborhood, scale: float):
        import natten

        with warnings.catch_warnings():
            # natten's CPU path goes through torch's eager flex attention, which warns on every call.
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("ignore", FutureWarning)
            extra = {"torch_compile": True} if self.compile_flex and q.dtype in (torch.float16, torch.bfloat16) else {}
            return natten.na2d(
                q, k, v, kernel_size=nb.kernel_size, dilation=nb.dilation, is_causal=nb.is_causal, scale=scale,
                **extra,
            )
