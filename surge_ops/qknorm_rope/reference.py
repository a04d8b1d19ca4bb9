"""The fused NAD attention core in plain torch: the specification of ``na2d_qknorm_rope``.

packed qkv [B, X, Y, 3 * heads * D] -> q, k, v -> LayerNorm(q), LayerNorm(k) per head over D ->
2-D RoPE on q and k -> neighborhood attention -> [B, X, Y, heads * D].
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from .._checks import Neighborhood
from ..na2d.reference import na2d_reference, na2d_reference_backward
from .rope import apply_rope, neighborhood_temperature, rope_tables


class NormParams(NamedTuple):
    """The LayerNorm parameters of q and k, ``[D]`` each (``nn.LayerNorm``'s): the ``norm_params`` every
    backend takes (any sequence of the four in this order serves)."""

    q_norm_weight: Tensor
    q_norm_bias: Tensor
    k_norm_weight: Tensor
    k_norm_bias: Tensor


def split_qkv(qkv: torch.Tensor, heads: int):
    B, X, Y, C = qkv.shape
    return qkv.view(B, X, Y, 3, heads, C // (3 * heads)).unbind(3)


def layer_norm(x, weight, bias, eps: float):
    """LayerNorm over the last dim. Parameters of x's dtype: torch's own; of another dtype: computed in
    fp32 (float64 if anything is) with the parameters as they are, rounded to x's dtype."""
    if weight.dtype == bias.dtype == x.dtype:
        return F.layer_norm(x, x.shape[-1:], weight, bias, eps)
    compute = functools.reduce(torch.promote_types, (x.dtype, weight.dtype, bias.dtype, torch.float32))
    return F.layer_norm(x.to(compute), x.shape[-1:], weight.to(compute), bias.to(compute), eps).to(x.dtype)


def normalize_and_rotate(q, k, norm_params, nb: Neighborhood, eps: float, rope: bool):
    """LayerNorm (affine, per head over D) and then RoPE, applied to q and k."""
    q_weight, q_bias, k_weight, k_bias = norm_params
    D = q.shape[-1]
    q = layer_norm(q, q_weight, q_bias, eps)
    k = layer_norm(k, k_weight, k_bias, eps)
    if rope:
        temperature = neighborhood_temperature(nb.kernel_size, nb.dilation)
        sin, cos = rope_tables(q.shape[1], q.shape[2], D, temperature, q.device)
        q, k = apply_rope(q, sin, cos), apply_rope(k, sin, cos)
    return q, k


def na2d_qknorm_rope_reference(qkv, norm_params, heads: int, nb: Neighborhood, eps: float, rope: bool, scale: float):
    """Returns (out [B, X, Y, heads * D], lse [B, X, Y, heads]); differentiable through autograd."""
    q, k, v = split_qkv(qkv, heads)
    q, k = normalize_and_rotate(q, k, norm_params, nb, eps, rope)
    out, lse = na2d_reference(q, k, v, nb, scale)
    return out.flatten(-2), lse


def _layer_norm_backward(grad, x, weight, eps):
    """d LayerNorm(x) over the last dim, in grad's dtype (at least fp32): (dx, dweight, dbias)."""
    x = x.to(grad.dtype)
    centered = x - x.mean(-1, keepdim=True)
    rstd = torch.rsqrt(centered.square().mean(-1, keepdim=True) + eps)  # (not var(): it warns on an empty batch)
    normed = centered * rstd
    dnormed = grad * weight.to(grad.dtype)
    dx = rstd * (dnormed - dnormed.mean(-1, keepdim=True) - normed * (dnormed * normed).mean(-1, keepdim=True))
    reduce_dims = tuple(range(grad.dim() - 1))
    return dx, (grad * normed).sum(reduce_dims), grad.sum(reduce_dims)


def na2d_qknorm_rope_reference_backward(grad_out, qkv, norm_params, heads, nb, eps, rope, scale):
    """Gradients for (qkv, q_weight, q_bias, k_weight, k_bias) with O(N k^2) memory, the chain rule
    written out: attention through the chunked na2d backward, then RoPE (a rotation: its transpose
    rotates by -angle), then LayerNorm."""
    q, k, v = split_qkv(qkv, heads)
    q_n, k_n = normalize_and_rotate(q, k, norm_params, nb, eps, rope)
    dq, dk, dv = na2d_reference_backward(grad_out.view(q.shape), q_n, k_n, v, nb, scale)
    acc = torch.promote_types(qkv.dtype, torch.float32)
    dq, dk = dq.to(acc), dk.to(acc)
    if rope:
        temperature = neighborhood_temperature(nb.kernel_size, nb.dilation)
        sin, cos = rope_tables(q.shape[1], q.shape[2], q.shape[-1], temperature, q.device)
        dq, dk = apply_rope(dq, -sin, cos), apply_rope(dk, -sin, cos)
    q_weight, _, k_weight, _ = norm_params
    dq, dq_weight, dq_bias = _layer_norm_backward(dq, q, q_weight, eps)
    dk, dk_weight, dk_bias = _layer_norm_backward(dk, k, k_weight, eps)
    dqkv = torch.stack([dq, dk, dv.to(acc)], dim=3).reshape(qkv.shape).to(qkv.dtype)
    grads = (dq_weight, dq_bias, dk_weight, dk_bias)
    return (dqkv, *(g.to(p.dtype) for g, p in zip(grads, norm_params)))
