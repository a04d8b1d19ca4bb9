"""The ``cuda`` backend of ``na2d``: the compiled kernels in ``csrc/na2d`` (``torch.ops.surge_ops_C``).

bf16/fp16 run on tensor cores (mma.sync, fp32 accumulation). fp32 follows
``torch.backends.cuda.matmul.allow_tf32``, read at every call: allowed, it runs on the tensor cores as
TF32 (operands rounded to nearest); not allowed, the exact FMA kernels run (IEEE fp32).
Tensors are read through their strides; one that is not 16-byte aligned is copied first.
"""

from __future__ import annotations

import torch

from .._backend import Backend
from .._checks import Neighborhood
from .._extension import cuda_ops, cuda_unavailable
from .._limits import ALIGNMENT_BYTES, MAX_GRID, MAX_KERNEL, NA2D_HEAD_DIMS as HEAD_DIMS  # noqa: F401 (MAX_GRID: users)

DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def aligned(t: torch.Tensor) -> torch.Tensor:
    """``t`` itself when the kernels can read it in place (contiguous head dim, 16-byte rows), else a
    fresh contiguous copy (a clone: ``contiguous()`` would return a contiguous but misaligned view as is)."""
    element, rule = t.element_size(), ALIGNMENT_BYTES
    ok = t.stride(-1) == 1 and t.data_ptr() % rule == 0 and all((s * element) % rule == 0 for s in t.stride()[:-1])
    return t if ok else t.clone(memory_format=torch.contiguous_format)


def neighborhood_refusal(nb: Neighborhood) -> str | None:
    if any(nb.is_causal):
        return "causal neighbourhoods are not implemented in the CUDA kernels"
    if max(nb.kernel_size) > MAX_KERNEL:
        return f"kernel_size {nb.kernel_size} exceeds the CUDA kernels' maximum of {MAX_KERNEL}"
    return None


def tensor_refusal(t: torch.Tensor, head_dim: int, head_dims=HEAD_DIMS) -> str | None:
    if t.device.type != "cuda":
        return f"tensors are on {t.device}, the CUDA kernels need a CUDA device"
    if t.dtype not in DTYPES:
        return f"dtype {t.dtype} is not supported by the CUDA kernels (float32, bfloat16, float16)"
    if head_dim not in head_dims:
        return f"head_dim {head_dim} is not supported by the CUDA kernels ({', '.join(map(str, head_dims))})"
    return None


def grid_refusal(batch: int, heads: int) -> str | None:
    if batch > MAX_GRID or heads > MAX_GRID:
        return f"batch {batch} or heads {heads} exceeds the CUDA kernels' launch grid ({MAX_GRID})"
    return None


def allow_tf32() -> bool:
    return bool(torch.backends.cuda.matmul.allow_tf32)


class CudaBackend(Backend):
    name = "cuda"

    def unavailable(self) -> str | None:
        return cuda_unavailable()

    def unsupported(self, q, k, v, nb: Neighborhood, scale) -> str | None:
        return tensor_refusal(q, q.shape[-1]) or neighborhood_refusal(nb) or grid_refusal(q.shape[0], q.shape[3])

    def forward(self, q, k, v, nb: Neighborhood, scale: float):
        q, k, v = aligned(q), aligned(k), aligned(v)
        return cuda_ops().na2d_fwd(q, k, v, list(nb.kernel_size), list(nb.dilation), scale, allow_tf32())

    def backward(self, grad_out, q, k, v, out, lse, nb: Neighborhood, scale: float):
        grad_out, q, k, v, out = (aligned(t) for t in (grad_out, q, k, v, out))
        return cuda_ops().na2d_bwd(
            grad_out, q, k, v, out, lse, list(nb.kernel_size), list(nb.dilation), scale, allow_tf32()
        )


BACKEND = CudaBackend()
