"""``surge_ops.na2d_qknorm_rope``: the fused NAD attention core (QK-LayerNorm + 2-D RoPE + na2d)."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .. import _checks
from .. import _validation as check
from .._checks import Neighborhood
from .._validation import InvalidType, InvalidValue
from .._backend import QkNormRopeBackend
from .._dispatch import Dispatcher, plain_eager
from .._opdef import OpDef
from . import cuda, triton, triton_tma
from .backends import TorchBackend
from .reference import NormParams

# In order of preference for backend=None: the TMA main loop first, which refuses it outside
# surge_ops.device_time_only() (its host time), then _dispatch.KERNEL_PREFERENCE.
dispatcher: Dispatcher[QkNormRopeBackend] = Dispatcher("na2d_qknorm_rope")
for _backend in (triton_tma.BACKEND, cuda.BACKEND, triton.BACKEND, TorchBackend()):
    dispatcher.register(_backend)


def check_inputs(qkv: Tensor, norm_params: Sequence[Tensor], heads: int, rope: bool) -> int:
    """Checks the packed input, the LayerNorm parameters and ``heads``; returns the head dim."""
    _checks.floating(qkv, "qkv")
    if qkv.dim() != 4:
        raise InvalidValue("qkv", "must be [batch, X, Y, 3 * heads * head_dim] (4-D)", qkv,
                           shown=f"shape {tuple(qkv.shape)}")
    heads = check.integer_at_least("heads", heads, 1)
    if qkv.shape[-1] % (3 * heads):
        raise InvalidValue("qkv", f"must have a last dim divisible by 3 * heads = {3 * heads}", qkv,
                           shown=f"shape {tuple(qkv.shape)}")
    head_dim = qkv.shape[-1] // (3 * heads)
    _checks.at_least_one("qkv", head_dim, "head_dim = last dim / (3 * heads)", qkv.shape)
    if rope and head_dim % 4:
        raise InvalidValue("qkv", "must have a head_dim divisible by 4 for 2-D RoPE (or pass rope=False)", qkv,
                           shown=f"head_dim {head_dim}")
    for name, p in zip(NormParams._fields, norm_params):
        _checks.floating(p, name)
        # The op computes in qkv's precision (fp32 at least) and returns qkv's dtype: float64 parameters ask
        # for a precision it would not deliver, and once got a float32 result without a word. fp32 or
        # narrower parameters beside a 16-bit qkv are what autocast hands over: those stay.
        if p.dtype == torch.float64 and qkv.dtype != torch.float64:
            raise InvalidType(name, f"must not be float64 beside qkv of dtype {qkv.dtype} (the op computes in qkv's "
                              "precision and returns its dtype): cast the parameter to qkv's dtype, or qkv to "
                              "float64", p, shown=f"{p.dtype}")
        if p.shape != (head_dim,):
            raise InvalidValue(name, f"must have shape ({head_dim},) (the head dim)", p, shown=f"shape {tuple(p.shape)}")
        if p.device != qkv.device:
            raise InvalidValue(name, f"must be on qkv's device {qkv.device}", p, shown=f"{p.device}")
    return head_dim


def na2d_qknorm_rope(
    qkv: Tensor,
    q_norm_weight: Tensor,
    q_norm_bias: Tensor,
    k_norm_weight: Tensor,
    k_norm_bias: Tensor,
    *,
    heads: int,
    kernel_size: int | Sequence[int],
    dilation: int | Sequence[int] = 1,
    eps: float = 1e-6,
    rope: bool = True,
    scale: float | None = None,
    backend: str | None = None,
) -> Tensor:
    """The NAD block's attention between its ``qkv`` and ``proj`` Linears, in one op.

    ``qkv`` is the packed ``[B, X, Y, 3 * heads * D]`` output of the qkv Linear. q and k are
    LayerNormed per head over D (affine parameters of shape ``[D]``), rotated by axial 2-D RoPE
    (timm's ``RotaryEmbeddingCat``, temperature ``max(1, (dilation * (kernel_size - 1) + 1) / pi)``),
    and attend to their neighbourhood as :func:`surge_ops.na2d`. Returns ``[B, X, Y, heads * D]``.
    The LayerNorm parameters may have another floating dtype than ``qkv`` (autocast hands fp32 ones
    beside bf16 / fp16 ``qkv``): LayerNorm runs in fp32 (at least) with them as they are, its output
    rounded to ``qkv``'s dtype, their gradients in their own dtypes. float64 parameters need a float64
    ``qkv`` (TypeError otherwise, naming the parameter: the op would compute and return in ``qkv``'s
    precision). ``eps`` > 0 (finite), ``rope`` a bool; an empty batch gives an empty output.
    """
    norm_params = (q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias)  # NormParams' order
    rope = check.boolean("rope", rope)
    head_dim = check_inputs(qkv, norm_params, heads, rope)
    eps = check.positive("eps", eps)
    nb = _checks.neighborhood(kernel_size, dilation, False, qkv.shape[1:3])
    scale = _checks.resolve_scale(scale, head_dim)
    if _checks.empty_batch(qkv):
        chosen = dispatcher.reference(backend)
    else:
        chosen = dispatcher.select(backend, qkv, norm_params, heads, nb, eps, rope, scale)
    tensors = (qkv, *norm_params)
    if plain_eager(*tensors):
        out, _ = OP.eager(chosen, tensors, (heads, nb, eps, rope, scale))
        return out
    out, _ = na2d_qknorm_rope_forward(*tensors, *OP.params_of(heads, nb, eps, rope, scale), chosen.name)
    return out


def fused_fake(qkv, q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias, heads, *rest):
    """(out [B, X, Y, heads * D] like qkv, lse [B, X, Y, heads] fp32)."""
    B, X, Y, C = qkv.shape
    return qkv.new_empty(B, X, Y, C // 3), qkv.new_empty(B, X, Y, heads, dtype=torch.float32)


# Backends: forward(qkv, norm_params, heads, nb, eps, rope, scale) -> (out, lse) and
# backward(grad_out, qkv, norm_params, out, lse, heads, nb, eps, rope, scale) -> (d qkv, d norm_params...).
OP = OpDef(
    "surge_ops::na2d_qknorm_rope",
    tensors=("qkv", NormParams),
    params={"heads": int, "kernel_size": list[int], "dilation": list[int], "eps": float, "rope": bool,
            "scale": float},
    outputs=("out", "lse"),
    differentiable=("out",),
    fake=fused_fake,
    backend=dispatcher,
    config=lambda heads, kernel_size, dilation, eps, rope, scale: (
        heads, Neighborhood(tuple(kernel_size), tuple(dilation), (False, False)), eps, rope, scale),
    params_of=lambda heads, nb, eps, rope, scale: (heads, list(nb.kernel_size), list(nb.dilation), eps, rope, scale),
)
na2d_qknorm_rope_forward, na2d_qknorm_rope_backward = OP.forward_op, OP.backward_op
EagerQkNormRope = OP.eager_function
