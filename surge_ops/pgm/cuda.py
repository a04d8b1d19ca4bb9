"""The ``cuda`` backend of ``pgm_loss``: ``surge_ops_C::pgm_forward`` from ``csrc/pgm/pgm.cu``.

One call counts the pairs, computes the loss partials and d loss / d pred in one pass over the data,
and sums the partials in a fixed order. A NaN/inf point in a counted pair propagates into the loss
and the gradient (no error is raised).
"""

from __future__ import annotations

import torch

from .._backend import Backend
from .._extension import cuda_ops, cuda_unavailable


class CudaBackend(Backend):
    name = "cuda"

    def unavailable(self) -> str | None:
        return cuda_unavailable()

    def unsupported(self, pred, gt, valid, edge_mask) -> str | None:
        if pred.device.type != "cuda":
            return f"the CUDA kernels need CUDA tensors, got {pred.device.type} tensors"
        if pred.dtype == torch.float64:
            return "float64 point maps are computed by the torch backend only"
        if pred.numel() >= 2**31:
            return "point maps of 2^31 elements or more are not supported by the CUDA kernels"
        return None

    def forward(self, pred, gt, valid, edge_mask, eps: float, per_sample: bool, compute_grad: bool):
        return cuda_ops().pgm_forward(pred, gt, valid, edge_mask, eps, per_sample, compute_grad)


BACKEND = CudaBackend()
