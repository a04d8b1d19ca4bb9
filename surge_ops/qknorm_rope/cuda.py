"""The ``cuda`` backend of ``na2d_qknorm_rope``: the na2d kernels of ``csrc/na2d`` with QK-LayerNorm
+ RoPE applied as q and the key halo are staged (bf16/fp16 forward) or by row passes (fp32, backward)
(``torch.ops.surge_ops_C.na2d_qknorm_rope_fwd`` / ``_bwd``; design in docs/kernels.md)."""

from __future__ import annotations

import functools

import torch

from .._checks import Neighborhood
from .._extension import cuda_ops, cuda_unavailable
from .._limits import QKNORM_ROPE_CUDA_HEAD_DIMS as HEAD_DIMS
from ..na2d.cuda import aligned, allow_tf32, grid_refusal, neighborhood_refusal, tensor_refusal
from .rope import band_frequencies, neighborhood_temperature

# Where the 16-bit forward applies QK-LayerNorm + RoPE (csrc/na2d/qknorm_rope.cu; fp32 is always
# "prepass"): "staged" normalises the query tile and every staged key row in shared memory, so the
# normalised q and k never reach global memory; "key-prepass" writes the normalised k with a row pass
# and normalises only the query tile in the kernel; "prepass" writes both, then runs plain na2d.
FORWARD_NORMS = ("staged", "key-prepass", "prepass")
# With the D/8-threads-a-row pass, prepass ties key-prepass at every NAD stage and wins at 512^2 x 1
# (0.233 against 0.241 ms bf16, H100): normalising the query tile inside the kernel costs more than the
# q half of the row pass; staged is 1.3-1.5x slower (docs/kernels.md, 2026-12-14).
DEFAULT_FORWARD_NORM = "prepass"
# The backward's LayerNorm/RoPE gradient pass: "warp-rows" runs one warp a (token, head) row (2.3x its
# floor at 512^2 x 1 bf16, H100); "group-rows" runs D/8 threads a row with 16-byte accesses, like the
# forward's row pass, and takes the fused forward + backward from 1.068 to 0.970 ms at 512^2 x 1 bf16
# (device time, H100; 4-8 % faster at 32^2 and 128^2 too: docs/kernels.md, 2026-12-14).
NORM_BACKWARDS = ("warp-rows", "group-rows")
DEFAULT_NORM_BACKWARD = "group-rows"


@functools.lru_cache(maxsize=32)
def rope_frequencies(nb: Neighborhood, head_dim: int, device: torch.device) -> torch.Tensor:
    """The D/4 band frequencies (``rope.band_frequencies``). Cached: they depend on the neighbourhood
    and head dim only, and building them is four small launches per call."""
    return band_frequencies(head_dim, neighborhood_temperature(nb.kernel_size, nb.dilation), device)


class _Choice:
    """An attribute that only takes one of ``choices`` (a ValueError naming it otherwise)."""

    def __init__(self, choices: tuple[str, ...]):
        self.choices = choices

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, owner=None):
        return self if obj is None else obj.__dict__[self.name]

    def __set__(self, obj, value: str) -> None:
        if value not in self.choices:
            raise ValueError(f"{self.name} must be one of {self.choices}, got {value!r}")
        obj.__dict__[self.name] = value


class CudaBackend:
    """``forward_norm``: one of ``FORWARD_NORMS``; ``norm_backward``: one of ``NORM_BACKWARDS``. The
    variants are kept so that benchmarks can compare them (``bench_na2d.py --impls fused-cuda-kernels
    fused-cuda-key-prepass-kernels fused-cuda-group-rows-kernels ...``)."""

    name = "cuda"
    forward_norm = _Choice(FORWARD_NORMS)
    norm_backward = _Choice(NORM_BACKWARDS)

    def __init__(self, forward_norm: str = DEFAULT_FORWARD_NORM, norm_backward: str = DEFAULT_NORM_BACKWARD):
        self.forward_norm = forward_norm
        self.norm_backward = norm_backward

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
            self.forward_norm,
        )

    def backward(self, grad_out, qkv, norm_params, out, lse, heads, nb: Neighborhood, eps, rope, scale):
        freqs = rope_frequencies(nb, qkv.shape[-1] // (3 * heads), qkv.device) if rope else None
        return cuda_ops().na2d_qknorm_rope_bwd(
            grad_out, aligned(qkv), *norm_params, freqs, out, lse, heads, list(nb.kernel_size), list(nb.dilation), eps,
            scale, allow_tf32(), self.norm_backward,
        )


BACKEND = CudaBackend()
