"""The ``triton`` backend of ``pgm_loss``: kernels in ``_triton_kernels.py``.

Runs on CUDA tensors, or on CPU tensors when ``TRITON_INTERPRET=1`` is set before triton is imported.
A NaN/inf point in a counted pair propagates into the loss and the gradient (no error is raised).
"""

from __future__ import annotations

import torch

from .._backend import Backend
from .._triton import cdiv, device_refusal, interpreter_refusal, triton_unavailable

BLOCK_H, BLOCK_W = 16, 32


def _launch_shape(pred: torch.Tensor) -> tuple[int, tuple[int, int]]:
    """Tiles per row of tiles, and the grid (tiles per sample, samples)."""
    B, H, W, _ = pred.shape
    n_tiles_w = cdiv(W, BLOCK_W)
    return n_tiles_w, (n_tiles_w * cdiv(H, BLOCK_H), B)


class TritonBackend(Backend):
    name = "triton"

    def unavailable(self) -> str | None:
        return triton_unavailable()

    def unsupported(self, pred, gt, valid, edge_mask) -> str | None:
        reason = device_refusal(pred)
        if reason is not None:
            return reason
        if pred.dtype == torch.float64:
            return "float64 point maps are computed by the torch backend only"
        return None

    def auto_refusal(self, pred, *args) -> str | None:
        return interpreter_refusal(pred)

    def forward(self, pred, gt, valid, edge_mask, eps: float, per_sample: bool, compute_grad: bool):
        from . import _triton_kernels as k

        B, H, W, _ = pred.shape
        grad = torch.empty_like(pred) if compute_grad else pred.new_empty((0,))
        if pred.numel() == 0:
            return pred.new_zeros((B,), dtype=torch.float32), grad.zero_()
        n_tiles_w, grid = _launch_shape(pred)
        valid_bytes = valid.view(torch.uint8)
        edge_bytes = valid_bytes if edge_mask is None else edge_mask.view(torch.uint8)
        flags = dict(HAS_EDGE=edge_mask is not None, BLOCK_H=BLOCK_H, BLOCK_W=BLOCK_W)
        tile_counts = torch.empty((B, grid[0], 2), dtype=torch.int32, device=pred.device)
        k._count_kernel[grid](valid_bytes, edge_bytes, tile_counts, H, W, n_tiles_w, **flags)
        counts = tile_counts.sum(1, dtype=torch.int64)
        partials = torch.empty((B, grid[0]), dtype=torch.float32, device=pred.device)
        k._loss_grad_kernel[grid](
            pred, gt, valid_bytes, edge_bytes, counts, partials, grad if compute_grad else pred,
            B, H, W, n_tiles_w, eps,
            PER_SAMPLE=per_sample, COMPUTE_GRAD=compute_grad, BLOCK_B=1 << max(B - 1, 0).bit_length(), **flags,
        )
        return partials.sum(1), grad


BACKEND = TritonBackend()
