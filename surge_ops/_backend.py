"""The backend interface, typed: what every op's :class:`~surge_ops._dispatch.Dispatcher` calls.

Every backend has a ``name`` and answers, with ``None`` (yes) or a reason (no):

* ``unavailable()``: can it run on this machine at all (extension built, package installed)?
* ``unsupported(*args)``: can it run *this* call (dtype, head dim, device, ...)? ``args`` are the
  arguments of its ``forward``;
* ``auto_refusal(*args)``: should ``backend=None`` pass it over although it could run the call (a CPU
  interpreter, a kernel not measured yet)? It still runs when asked for by name.

Then it either runs inside the op's custom ops, ``forward`` / ``backward`` (``delegate`` is None), or
takes the whole call itself, ``delegate`` (``forward`` and ``backward`` are None): natten, with its own
ops and autograd, and pgm's torch reference, differentiated by autograd. The ops test
``chosen.delegate is not None``; nothing probes for a method.

:class:`Backend` is the base with those defaults (no automatic refusal, no delegation); the protocols
below are the argument lists of each op kind, for the type checker and the reader.
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar, Optional, Protocol, Sequence

from torch import Tensor

from ._checks import Neighborhood, Window


class Backend:
    """Defaults of the optional members; a backend overrides what it has."""

    name: ClassVar[str] = ""
    forward: Optional[Callable[..., Any]] = None
    backward: Optional[Callable[..., Any]] = None
    delegate: Optional[Callable[..., Any]] = None
    # A HostTimeRefusal of every automatic call outside surge_ops.device_time_only(), whatever the call:
    # checked before ``unsupported`` (the Hopper main loop's checks would cost an eager call host time
    # only to be refused for it).
    host_time: ClassVar[Optional[str]] = None

    def unavailable(self) -> str | None:
        return None

    def unsupported(self, *args) -> str | None:
        return None

    def auto_refusal(self, *args) -> str | None:
        return None


# Members a dispatcher requires, and those it gives the defaults of Backend where a backend leaves them out.
REQUIRED = ("name", "unavailable", "unsupported")
OPTIONAL = ("auto_refusal", "host_time", "forward", "backward", "delegate")


class BackendProtocol(Protocol):
    name: str
    delegate: Optional[Callable[..., Any]]

    def unavailable(self) -> str | None: ...

    def unsupported(self, *args) -> str | None: ...

    def auto_refusal(self, *args) -> str | None: ...


class Na2dBackend(BackendProtocol, Protocol):
    """``na2d``'s plain case (stride 1, no additional keys/values): the 2-D kernels."""

    def forward(self, q: Tensor, k: Tensor, v: Tensor, nb: Neighborhood, scale: float) -> tuple[Tensor, Tensor]: ...

    def backward(self, grad_out: Tensor, q: Tensor, k: Tensor, v: Tensor, out: Tensor, lse: Tensor,
                 nb: Neighborhood, scale: float) -> Sequence[Tensor]: ...


class NaBackend(BackendProtocol, Protocol):
    """``na1d`` / ``na2d`` / ``na3d``'s general case (``surge_ops/na/backends.py``); natten delegates."""

    def forward(self, q: Tensor, k: Tensor, v: Tensor, nb: Neighborhood | Window, scale: float,
                extra_keys: Tensor | None = None, extra_values: Tensor | None = None) -> tuple[Tensor, Tensor]: ...

    def backward(self, grad_out: Tensor, q: Tensor, k: Tensor, v: Tensor, out: Tensor, lse: Tensor,
                 nb: Neighborhood | Window, scale: float, extra_keys: Tensor | None = None,
                 extra_values: Tensor | None = None) -> Sequence[Tensor]: ...


class QkNormRopeBackend(BackendProtocol, Protocol):
    """``na2d_qknorm_rope``: ``norm_params`` the four LayerNorm parameters (``NormParams``)."""

    def forward(self, qkv: Tensor, norm_params: Sequence[Tensor], heads: int, nb: Neighborhood, eps: float,
                rope: bool, scale: float) -> tuple[Tensor, Tensor]: ...

    def backward(self, grad_out: Tensor, qkv: Tensor, norm_params: Sequence[Tensor], out: Tensor, lse: Tensor,
                 heads: int, nb: Neighborhood, eps: float, rope: bool, scale: float) -> Sequence[Tensor]: ...


class BlockTailBackend(BackendProtocol, Protocol):
    """``proj_residual_mlp``: ``weights`` a ``BlockTailWeights``."""

    def forward(self, attn: Tensor, x: Tensor, weights: Any, compute_dtype: Any) -> Tensor: ...

    def backward(self, grad_out: Tensor, attn: Tensor, x: Tensor, weights: Any,
                 compute_dtype: Any) -> Sequence[Tensor]: ...


class NADBlockBackend(BackendProtocol, Protocol):
    """``nad_block``: ``weights`` a ``NADBlockWeights``, ``cfg`` a ``BlockConfig``."""

    def forward(self, x: Tensor, weights: Any, cfg: Any) -> Tensor: ...

    def backward(self, grad_out: Tensor, x: Tensor, weights: Any, cfg: Any) -> Sequence[Tensor]: ...


class UnfusedQkBackend(BackendProtocol, Protocol):
    """NATTEN 0.17's ``na{1,2,3}d_qk`` (``surge_ops/na_unfused``): ``rpb`` empty where there is none,
    ``extra_keys`` ``[B, heads, n, D]`` (n = 0 when none)."""

    def forward(self, query: Tensor, key: Tensor, rpb: Tensor, extra_keys: Tensor, window: Any) -> Tensor: ...

    def backward(self, grad_attn: Tensor, query: Tensor, key: Tensor, rpb: Tensor, extra_keys: Tensor,
                 window: Any) -> Sequence[Tensor]: ...


class UnfusedAvBackend(BackendProtocol, Protocol):
    """NATTEN 0.17's ``na{1,2,3}d_av``: ``extra_values`` ``[B, heads, n, D]`` (n = 0 when none)."""

    def forward(self, attn: Tensor, value: Tensor, extra_values: Tensor, window: Any) -> Tensor: ...

    def backward(self, grad_out: Tensor, attn: Tensor, value: Tensor, extra_values: Tensor,
                 window: Any) -> Sequence[Tensor]: ...


class PgmBackend(BackendProtocol, Protocol):
    """``pgm_loss``: the kernels' forward gives the per-sample loss and d loss / d pred (no backward);
    the torch reference delegates ``delegate(pred, gt, valid, edge_mask, eps, reduction)``."""

    def forward(self, pred: Tensor, gt: Tensor, valid: Tensor, edge_mask: Tensor | None, eps: float,
                per_sample: bool, compute_grad: bool) -> tuple[Tensor, Tensor]: ...
