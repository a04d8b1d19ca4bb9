"""``surge_ops.na2d_qknorm_rope``: the fused NAD attention core (QK-LayerNorm + 2-D RoPE + na2d)."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .. import _checks
from .. import _validation as check
from .._checks import Neighborhood
from .._validation import InvalidType, InvalidValue
from .._dispatch import Dispatcher, kernel_backends, plain_eager, records_grad
from .backends import TorchBackend

dispatcher = Dispatcher("na2d_qknorm_rope")
for _backend in (*kernel_backends(__package__), TorchBackend()):
    dispatcher.register(_backend)


def check_inputs(qkv: Tensor, norm_params: dict[str, Tensor], heads: int, rope: bool) -> int:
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
    for name, p in norm_params.items():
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
    norm_params = {
        "q_norm_weight": q_norm_weight, "q_norm_bias": q_norm_bias,
        "k_norm_weight": k_norm_weight, "k_norm_bias": k_norm_bias,
    }
    rope = check.boolean("rope", rope)
    head_dim = check_inputs(qkv, norm_params, heads, rope)
    eps = check.positive("eps", eps)
    nb = _checks.neighborhood(kernel_size, dilation, False, qkv.shape[1:3])
    scale = _checks.resolve_scale(scale, head_dim)
    params = list(norm_params.values())
    if _checks.empty_batch(qkv):
        chosen = dispatcher.reference(backend)
    else:
        chosen = dispatcher.select(backend, qkv, params, heads, nb, eps, rope, scale)
    if plain_eager(qkv, *params):
        if records_grad(qkv, *params):
            return EagerQkNormRope.apply(qkv, *params, chosen, heads, nb, eps, rope, scale)
        return chosen.forward(qkv, params, heads, nb, eps, rope, scale)[0]
    out, _ = na2d_qknorm_rope_forward(
        qkv, *params, heads, list(nb.kernel_size), list(nb.dilation), eps, rope, scale, chosen.name
    )
    return out


def _nb(kernel_size, dilation) -> Neighborhood:
    return Neighborhood(tuple(kernel_size), tuple(dilation), (False, False))


@torch.library.custom_op("surge_ops::na2d_qknorm_rope_forward", mutates_args=())
def na2d_qknorm_rope_forward(
    qkv: Tensor, q_norm_weight: Tensor, q_norm_bias: Tensor, k_norm_weight: Tensor, k_norm_bias: Tensor,
    heads: int, kernel_size: list[int], dilation: list[int], eps: float, rope: bool, scale: float, backend: str,
) -> tuple[Tensor, Tensor]:
    params = [q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias]
    out, lse = dispatcher.get(backend).forward(qkv, params, heads, _nb(kernel_size, dilation), eps, rope, scale)
    return out, lse


@na2d_qknorm_rope_forward.register_fake
def _(qkv, q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias, heads, kernel_size, dilation, eps, rope, scale, backend):
    B, X, Y, C = qkv.shape
    return qkv.new_empty(B, X, Y, C // 3), qkv.new_empty(B, X, Y, heads, dtype=torch.float32)


@torch.library.custom_op("surge_ops::na2d_qknorm_rope_backward", mutates_args=())
def na2d_qknorm_rope_backward(
    grad_out: Tensor, qkv: Tensor, q_norm_weight: Tensor, q_norm_bias: Tensor, k_norm_weight: Tensor,
    k_norm_bias: Tensor, out: Tensor, lse: Tensor, heads: int, kernel_size: list[int], dilation: list[int],
    eps: float, rope: bool, scale: float, backend: str,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    params = [q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias]
    grads = dispatcher.get(backend).backward(
        grad_out, qkv, params, out, lse, heads, _nb(kernel_size, dilation), eps, rope, scale
    )
    return tuple(grads)


@na2d_qknorm_rope_backward.register_fake
def _(grad_out, qkv, q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias, out, lse, *rest):
    return (torch.empty_like(qkv), torch.empty_like(q_norm_weight), torch.empty_like(q_norm_bias),
            torch.empty_like(k_norm_weight), torch.empty_like(k_norm_bias))


def _setup_context(ctx, inputs, output):
    qkv, qw, qb, kw, kb, *params = inputs
    ctx.params = params
    ctx.save_for_backward(qkv, qw, qb, kw, kb, *output)


def _backward(ctx, grad_out, grad_lse):
    qkv, qw, qb, kw, kb, out, lse = ctx.saved_tensors
    grads = na2d_qknorm_rope_backward(grad_out.contiguous(), qkv, qw, qb, kw, kb, out, lse, *ctx.params)
    return (*grads, None, None, None, None, None, None, None)


na2d_qknorm_rope_forward.register_autograd(_backward, setup_context=_setup_context)


class EagerQkNormRope(torch.autograd.Function):
    """The custom op's autograd, straight onto the backend: for plain eager calls (see plain_eager)."""

    @staticmethod
    def forward(ctx, qkv, q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias, backend, heads, nb, eps, rope,
                scale):
        params = [q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias]
        out, lse = backend.forward(qkv, params, heads, nb, eps, rope, scale)
        ctx.save_for_backward(qkv, *params, out, lse)
        ctx.args = (backend, heads, nb, eps, rope, scale)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        qkv, qw, qb, kw, kb, out, lse = ctx.saved_tensors
        backend, heads, nb, eps, rope, scale = ctx.args
        grads = backend.backward(grad_out.contiguous(), qkv, [qw, qb, kw, kb], out, lse, heads, nb, eps, rope, scale)
        return (*grads, None, None, None, None, None, None)
