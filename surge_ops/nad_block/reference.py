"""The readable specification of ``nad_block``: one whole NAD block, as the composition of the
references of the ops it fuses.

With ``x`` the block's input ``[B, X, Y, C]`` and ``cd`` the compute dtype (the autocast dtype inside
an autocast region, else x's)::

    qkv = qkv_linear(x)                                  # operands and output in cd
    a   = na2d_qknorm_rope(qkv, q/k LayerNorm, RoPE)     # surge_ops.qknorm_rope's reference
    y   = x + proj(a)                                    # surge_ops.proj_residual_mlp's reference
    out = y + fc2(relu(fc1(y)))

which is what the released block's module chain computes (no pre-norms, no LayerScale, ReLU MLP).
The result has the residual stream's dtype, ``promote(x.dtype, cd)``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from .._checks import Neighborhood
from ..proj_residual_mlp.reference import BlockTailWeights, proj_residual_mlp_reference
from ..qknorm_rope.reference import na2d_qknorm_rope_reference


class NADBlockWeights(NamedTuple):
    """A NAD block's parameters, ``nn.Linear`` layout (``[out, in]``) and ``nn.LayerNorm``'s ``[D]``.

    ``qkv_weight`` is ``[3C, C]`` with its output channels ordered (q/k/v, head, D) as the released
    block reshapes them."""

    qkv_weight: Tensor
    qkv_bias: Tensor
    q_norm_weight: Tensor
    q_norm_bias: Tensor
    k_norm_weight: Tensor
    k_norm_bias: Tensor
    proj_weight: Tensor
    proj_bias: Tensor
    fc1_weight: Tensor
    fc1_bias: Tensor
    fc2_weight: Tensor
    fc2_bias: Tensor

    @property
    def norm_params(self) -> list[Tensor]:
        return [self.q_norm_weight, self.q_norm_bias, self.k_norm_weight, self.k_norm_bias]

    @property
    def tail(self) -> BlockTailWeights:
        return BlockTailWeights(self.proj_weight, self.proj_bias, self.fc1_weight, self.fc1_bias,
                                self.fc2_weight, self.fc2_bias)


class BlockConfig(NamedTuple):
    """Everything but the tensors: how the block attends and in which dtype it computes."""

    heads: int
    nb: Neighborhood
    eps: float
    rope: bool
    scale: float
    compute_dtype: torch.dtype


def qkv_linear(x: Tensor, weights: NADBlockWeights, compute_dtype: torch.dtype) -> Tensor:
    cd = compute_dtype
    return F.linear(x.to(cd), weights.qkv_weight.to(cd), weights.qkv_bias.to(cd))


def nad_block_reference(x: Tensor, weights: NADBlockWeights, cfg: BlockConfig) -> Tensor:
    """The block's output; differentiable through autograd (O(N k^2) memory, like the na2d reference)."""
    with torch.autocast(x.device.type, enabled=False):
        qkv = qkv_linear(x, weights, cfg.compute_dtype)
        attn, _ = na2d_qknorm_rope_reference(qkv, weights.norm_params, cfg.heads, cfg.nb, cfg.eps, cfg.rope, cfg.scale)
        return proj_residual_mlp_reference(attn, x, weights.tail, cfg.compute_dtype)
