"""The ``torch`` (reference) backend of ``proj_residual_mlp``.

Every backend (``surge_ops._backend.BlockTailBackend``) has ``unavailable()``,
``unsupported(attn, x, weights, compute_dtype)``, ``forward(attn, x, weights, compute_dtype) -> out`` and
``backward(grad_out, attn, x, weights, compute_dtype) -> (d attn, d x, d weights...)``.
"""

from __future__ import annotations

from .._backend import Backend
from .reference import proj_residual_mlp_reference, proj_residual_mlp_reference_backward


class TorchBackend(Backend):
    name = "torch"

    def forward(self, attn, x, weights, compute_dtype):
        return proj_residual_mlp_reference(attn, x, weights, compute_dtype)

    def backward(self, grad_out, attn, x, weights, compute_dtype):
        return proj_residual_mlp_reference_backward(grad_out, attn, x, weights, compute_dtype)
