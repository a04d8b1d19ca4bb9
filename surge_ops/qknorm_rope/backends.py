"""The ``torch`` (reference) backend of ``na2d_qknorm_rope``.

Every backend of this op (``surge_ops._backend.QkNormRopeBackend``) has ``unavailable()``,
``unsupported(qkv, norm_params, heads, nb, eps, rope, scale)``,
``forward(qkv, norm_params, heads, nb, eps, rope, scale) -> (out, lse)`` and
``backward(grad_out, qkv, norm_params, out, lse, heads, nb, eps, rope, scale) -> (dqkv, dqw, dqb, dkw, dkb)``.
"""

from __future__ import annotations

from .._backend import Backend
from .reference import na2d_qknorm_rope_reference, na2d_qknorm_rope_reference_backward


class TorchBackend(Backend):
    name = "torch"

    def forward(self, qkv, norm_params, heads, nb, eps, rope, scale):
        return na2d_qknorm_rope_reference(qkv, norm_params, heads, nb, eps, rope, scale)

    def backward(self, grad_out, qkv, norm_params, out, lse, heads, nb, eps, rope, scale):
        return na2d_qknorm_rope_reference_backward(grad_out, qkv, norm_params, heads, nb, eps, rope, scale)
