"""The ``cuda`` backend of ``na2d_qknorm_rope``: the na2d kernels of ``csrc/na2d`` after a QK-LayerNorm
+ RoPE row pass over q and k; the backward's gradient pass runs D/8 threads a row
(``torch.ops.surge_ops_C.na2d_qknorm_rope_fwd`` / ``_bwd``; design in docs/kernels.md).

The variants that lost, the forward's "staged" and "key-prepass" (normalising in the tensor-core
kernel) and the backward's "warp-rows" gradient pass, were deleted on 2026-12-24 (nothing selected them;
their numbers stay in docs/kernels.md and benchmarks/results/)."""

from __future__ import annotations

import functools

import torch

from .._backend import Backend
from .._checks import Neighborhood
from .._extension import cuda_ops, cuda_unavailable
from .._limits import QKNORM_ROPE_CUDA_HEAD_DIMS as HEAD_DIMS
from ..na2d.cuda import aligned, allow_tf32, grid_refusal, neighborhood_refusal, tensor_refusal
from .rope import band_frequencies, neighborhood_temperature


@functools.lru_cache(maxsize=32)
def rope_frequencies(nb: Neighborhood, head_dim: int, device: torch.device) -> torch.Tensor:
    """The D/4 band frequencies (``rope.band_frequencies``). Cached: they depend on the neighbourhood
    and head dim only, and building them is four small launches per call."""
    return band_frequencies(head_dim, neighborhood_temperature(nb.kernel_size, nb.dilation), device)


class CudaBackend(Backend):
    name = "cuda"

    def unavailable(self) -> str | None:
        return cuda_unavailable()

    def unsupported(self, qkv, norm_params, heads, nb: Neighborhood, eps, rope, scale) -> str | None:
        return (
            tensor_refusal(qkv, qkv.shape[-1] // (3 * heads), HEAD_DIMS)
            or neighborhood_refusal(nb)
            or grid_refusal(qkv.shape[0], heads)
        )

    def forward(self, qkv, norm_params, heads, nb: Neighborhood, eps, rope, scale):
        freqs = rope_frequencies(nb, qkv.shape[-1] // (3 * heads), qkv.device) if rope else None
        return cuda_ops().na2d_qknorm_rope_fwd(
            aligned(qkv), *norm_params, freqs, heads, list(nb.kernel_size), list(nb.dilation), eps, scale, allow_tf32(),
        )

    def backward(self, grad_out, qkv, norm_params, out, lse, heads, nb: Neighborhood, eps, rope, scale):
        freqs = rope_frequencies(nb, qkv.shape[-1] // (3 * heads), qkv.device) if rope else None
        return cuda_ops().na2d_qknorm_rope_bwd(
            grad_out, aligned(qkv), *norm_params, freqs, out, lse, heads, list(nb.kernel_size), list(nb.dilation), eps,
            scale, allow_tf32(),
        )


BACKEND = CudaBackend()
