"""Column sums of the backward kernels' row-major gradients: a bias's gradient is its output gradient
summed over the tokens, a ``[tokens, channels]`` tensor reduced over its long axis.

torch's ``sum(0)`` of a 16-bit tensor into fp32 runs at 3-11x the tensor's bytes over the copy
bandwidth at the NAD stages' shapes; the same sum as one GEMM row, ``ones[1, M] @ t`` with fp32
accumulation and an fp32 result (``torch.mm(..., out_dtype=torch.float32)``), runs at 1.0-1.6x
(``benchmarks/bench_bias_grads.py``, H100, 2026-12-25: 0.041 against 0.152 ms at 262144 x 192).
That form runs where it exists (CUDA, 16-bit inputs, an fp32 sum asked for); elsewhere ``sum``.
"""

from __future__ import annotations

import torch

_SIXTEEN_BIT = (torch.bfloat16, torch.float16)
# the ones row each (device, dtype) sums with, grown to the longest seen and sliced: one launch a sum
_ones: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}


def _ones_row(like: torch.Tensor, length: int) -> torch.Tensor:
    key = (like.device, like.dtype)
    row = _ones.get(key)
    if row is None or row.shape[1] < length:
        # outside any inference-mode or autograd context, so the cached row serves every later call;
        # not kept when made during a CUDA graph capture (its memory would be the graph's)
        with torch.inference_mode(False), torch.no_grad():
            size = length if row is None else max(length, 2 * row.shape[1])
            row = torch.ones(1, size, dtype=like.dtype, device=like.device)
        if like.device.type == "cuda" and torch.cuda.is_current_stream_capturing():
            return row[:, :length]
        _ones[key] = row
    return row[:, :length]


def gemm_sums(t: torch.Tensor, dtype: torch.dtype) -> bool:
    """Whether :func:`column_sums` takes the GEMM form for ``t`` summed into ``dtype``."""
    return (t.device.type == "cuda" and t.dtype in _SIXTEEN_BIT and dtype == torch.float32 and t.dim() == 2
            and t.stride(1) == 1 and t.shape[0] > 0 and not torch.compiler.is_compiling())


def column_sums(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``t.sum(0, dtype=dtype)`` of a 2-D ``t``: the sum over its rows, one value per column."""
    if gemm_sums(t, dtype):
        return torch.mm(_ones_row(t, t.shape[0]), t, out_dtype=torch.float32)[0]
    return t.sum(0, dtype=dtype)
