"""``surge_ops.na2d``: the 2-D kernels' dispatcher and custom op (the plain case: stride 1, no additional
keys/values), on the public function every rank shares (``surge_ops/na/op.py``); the general calls go
through that module's custom op to the kernel backends' general forms (``GENERAL_KERNELS``)."""

from __future__ import annotations

from torch import Tensor

from .._checks import Neighborhood
from .._backend import NaBackend
from .._dispatch import Dispatcher, plain_eager
from .._opdef import OpDef
from ..na import natten_args
from ..na import op as na_op
from ..na.backends import NattenBackend, PlainKernel, TorchBackend
from ..na.op import attention_fake
from ..na.triton import BACKEND as GENERAL_TRITON
from . import cuda, triton, triton_tma

# The kernel backends with general kernels too: Triton's take every 2-D call (stride, causal axes,
# additional keys/values); CUDA's stride form takes the non-causal strided ones without additional
# tokens (first: it measured faster, cuda.py).
GENERAL_KERNELS = {"cuda": cuda.GENERAL, "triton": GENERAL_TRITON}

# Order is preference for backend=None: the TMA main loop (outside surge_ops.device_time_only() its
# host time refuses it), then _dispatch.KERNEL_PREFERENCE; the kernels in front of natten and the reference.
dispatcher: Dispatcher[NaBackend] = Dispatcher("na2d", aliases=natten_args.NATTEN_NAMES)
for _backend in (*(PlainKernel(b, general=GENERAL_KERNELS.get(b.name))
                   for b in (triton_tma.BACKEND, cuda.BACKEND, triton.BACKEND)),
                 NattenBackend(), TorchBackend()):
    dispatcher.register(_backend)
na_op.DISPATCHERS[2] = dispatcher

PLAIN = OpDef(
    "surge_ops::na2d",
    tensors=("query", "key", "value"),
    params={"kernel_size": list[int], "dilation": list[int], "is_causal": list[bool], "scale": float},
    outputs=("out", "lse"),
    differentiable=("out",),
    fake=attention_fake,
    backend=dispatcher,
    config=lambda kernel_size, dilation, is_causal, scale: (
        Neighborhood(tuple(kernel_size), tuple(dilation), tuple(is_causal)), scale),
    params_of=lambda nb, scale: (*map(list, nb), scale),
)
na2d_forward, na2d_backward, EagerNa2d = PLAIN.forward_op, PLAIN.backward_op, PLAIN.eager_function


def run_plain(query: Tensor, key: Tensor, value: Tensor, nb: Neighborhood, scale: float, chosen):
    """(out, lse) of a plain call on the chosen backend: straight onto it in plain eager mode (autograd
    through ``EagerNa2d``), else through the custom op."""
    if plain_eager(query, key, value):
        return PLAIN.eager(chosen, (query, key, value), (nb, scale))
    return na2d_forward(query, key, value, *PLAIN.params_of(nb, scale), chosen.name)


na2d = na_op.define(2, dispatcher, run_plain)
