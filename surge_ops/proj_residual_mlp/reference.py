"""The readable specification of ``proj_residual_mlp``: the NAD block after its attention core.

With ``a`` the attention core's output and ``x`` the block's input (the residual stream)::

    y   = x + proj(a)
    out = y + fc2(relu(fc1(y)))

Every Linear takes its operands in ``compute_dtype`` (the autocast dtype, or the inputs' dtype) and
rounds its output to it, as eager torch does; each residual sum is rounded to the stream's dtype,
``promote(x.dtype, compute_dtype)``. The backward is written out (no autograd), so that every
backend's backward can run it inside a custom op; the tests check it against autograd of the forward.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor


class BlockTailWeights(NamedTuple):
    """The three Linear layers after the attention core, weights ``[out, in]`` as in ``nn.Linear``."""

    proj_weight: Tensor
    proj_bias: Tensor
    fc1_weight: Tensor
    fc1_bias: Tensor
    fc2_weight: Tensor
    fc2_bias: Tensor

    def to(self, dtype: torch.dtype) -> "BlockTailWeights":
        return BlockTailWeights(*(w.to(dtype) for w in self))


def residual_dtype(x: Tensor, compute_dtype: torch.dtype) -> torch.dtype:
    return torch.promote_types(x.dtype, compute_dtype)


def _hidden_and_stream(attn: Tensor, x: Tensor, w: BlockTailWeights, compute_dtype: torch.dtype):
    """(y, z): the residual stream after attention, and fc1's output before the ReLU."""
    y = (x + F.linear(attn.to(compute_dtype), w.proj_weight, w.proj_bias)).to(residual_dtype(x, compute_dtype))
    z = F.linear(y.to(compute_dtype), w.fc1_weight, w.fc1_bias)
    return y, z


def proj_residual_mlp_reference(attn: Tensor, x: Tensor, weights: BlockTailWeights,
                                compute_dtype: torch.dtype) -> Tensor:
    w = weights.to(compute_dtype)
    y, z = _hidden_and_stream(attn, x, w, compute_dtype)
    return (y + F.linear(F.relu(z), w.fc2_weight, w.fc2_bias)).to(y.dtype)


def proj_residual_mlp_reference_backward(grad_out: Tensor, attn: Tensor, x: Tensor, weights: BlockTailWeights,
                                         compute_dtype: torch.dtype) -> tuple[Tensor, ...]:
    """(d attn, d x, d proj_weight, d proj_bias, d fc1_weight, d fc1_bias, d fc2_weight, d fc2_bias),
    each in the dtype of the tensor it is the gradient of. Recomputes y and z (nothing is saved)."""
    w = weights.to(compute_dtype)
    y, z = _hidden_and_stream(attn, x, w, compute_dtype)
    C, hidden = w.fc1_weight.shape[1], w.fc1_weight.shape[0]
    flat = lambda t, width: t.reshape(-1, width)  # noqa: E731
    a_c, y_c, h = flat(attn.to(compute_dtype), C), flat(y.to(compute_dtype), C), flat(F.relu(z), hidden)
    d_m = flat(grad_out.to(compute_dtype), C)  # out = y + m
    d_z = torch.where(flat(z, hidden) > 0, d_m @ w.fc2_weight, 0)
    d_y = flat(grad_out, C).to(y.dtype) + (d_z @ w.fc1_weight).to(y.dtype)  # y feeds the sum and fc1
    d_y_c = d_y.to(compute_dtype)  # y = x + p, p = proj(a)
    sum_dtype = torch.promote_types(compute_dtype, torch.float32)  # bias gradients accumulate in fp32 at least
    grads = (
        (d_y_c @ w.proj_weight).reshape(attn.shape),
        d_y.reshape(x.shape),
        d_y_c.T @ a_c, d_y_c.sum(0, dtype=sum_dtype),
        d_z.T @ y_c, d_z.sum(0, dtype=sum_dtype),
        d_m.T @ h, d_m.sum(0, dtype=sum_dtype),
    )
    return tuple(g.to(t.dtype) for g, t in zip(grads, (attn, x, *weights)))
