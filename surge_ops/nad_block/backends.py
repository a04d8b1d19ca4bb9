"""The ``split`` and ``torch`` backends of ``nad_block``.

Every backend has ``unavailable()``, ``unsupported(x, weights, cfg)``, ``forward(x, weights, cfg) -> out``
(no autograd graph) and ``differentiable(x, weights, cfg) -> out`` (an autograd graph, built by the
backward when it recomputes the block from its input).

``split`` runs the block as the ops it is made of, each through its own dispatch: the qkv Linear
(cuBLAS on a GPU), ``na2d_qknorm_rope`` and ``proj_residual_mlp``. It is what runs where one kernel
for the whole block does not pay (the GEMM-bound wide stages), and it is every backend's recompute
path for the backward: its ops have fused backward kernels.
"""

from __future__ import annotations

import torch

from ..proj_residual_mlp.op import proj_residual_mlp
from ..qknorm_rope.op import na2d_qknorm_rope
from .reference import nad_block_reference, qkv_linear


def split_block(x, weights, cfg):
    with torch.autocast(x.device.type, enabled=False):
        qkv = qkv_linear(x, weights, cfg.compute_dtype)
        attn = na2d_qknorm_rope(
            qkv, *weights.norm_params, heads=cfg.heads, kernel_size=cfg.nb.kernel_size, dilation=cfg.nb.dilation,
            eps=cfg.eps, rope=cfg.rope, scale=cfg.scale,
        )
        return proj_residual_mlp(attn, x, *weights.tail)


class SplitBackend:
    name = "split"

    def unavailable(self) -> str | None:
        return None

    def unsupported(self, *args) -> str | None:
        return None

    def forward(self, x, weights, cfg):
        with torch.no_grad():
            return split_block(x, weights, cfg)

    def differentiable(self, x, weights, cfg):
        return split_block(x, weights, cfg)


class TorchBackend:
    name = "torch"

    def unavailable(self) -> str | None:
        return None

    def unsupported(self, *args) -> str | None:
        return None

    def forward(self, x, weights, cfg):
        with torch.no_grad():
            return nad_block_reference(x, weights, cfg)

    def differentiable(self, x, weights, cfg):
        return nad_block_reference(x, weights, cfg)
