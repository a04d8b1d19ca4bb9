"""The ``cuda`` backend of ``na2d_qknorm_rope``: the na2d kernels of ``csrc/na2d`` with QK-LayerNorm
+ RoPE applied as q and the key halo are staged (bf16/fp16 forward) or by row passes (fp32, backward)
(``torch.ops.surge_ops_C.na2d_qknorm_rope_fwd`` / ``_bwd``; design in docs/kernels.md)."""

from __future__ import annotations

import functools

import torch

from .._checks import Neighborhood
from .._extension import cuda_ops, cuda_unavailable
from ..na2d.cuda import aligned, allow_tf32, grid_refusal, neighborhood_refusal, tensor_refusal
from .rope import band_frequencies, neighborhood_temperature

HEAD_DIMS = (32, 64, 128)


@functools.lru_cache(maxsize=32)
def rope_frequencies(nb: Neighborhood, head_dim: int, device: torch.device) -> torch.Tensor:
    """The D/4 band frequencies (``rope.band_frequencies``). Cached: they depend on the neighbourhood
    and head dim only, and building them is four small launches per call."""
    return band_frequencies(head_dim, neighborhood_temperature(nb.kernel_size, nb.dilation), device)


class CudaBackend:
    """``norm_while_staging``: the 16-bit forward normalises q and each key row in shared memory
    (version 2, the default); False writes the normalised q and k with a row pass first and runs
    plain na2d (version 1, what fp32 always does), kept so that benchmarks can compare the two."""

    name = "cuda"

    def __init__(self, norm_while_staging: bool = True):
        self.norm_while_staging = norm_while_staging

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
            self.norm_while_staging,
        )

    def backward(self, grad_out, qkv, norm_params, out, lse, heads, nb: Neighborhood, eps, rope, scale):
        freqs = rope_frequencies(nb, qkv.shape[-1] // (3 * heads), qkv.device) if rope else None
        return cuda_ops().na2d_qknorm_rope_bwd(
            grad_out, aligned(qkv), *norm_params, freqs, out, lse, heads, list(nb.kernel_size), list(nb.dilation), eps,
            scale, allow_tf32(),
        )


BACKEND = CudaBackend()
