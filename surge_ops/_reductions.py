"""The backward's reductions over the tokens: a bias's gradient is its output gradient summed over
the tokens (a ``[tokens, channels]`` tensor reduced over its long axis, or a conv's ``[N, C, H, W]``
over all but its channels), a weight's the product of that gradient with the layer's input over the
tokens.

torch's ``sum(0)`` of a 16-bit tensor into fp32 runs at 3-11x the tensor's bytes over the copy
bandwidth at the NAD stages' shapes; the same sum as one GEMM row, ``ones[1, M] @ t`` with fp32
accumulation and an fp32 result (``torch.mm(..., out_dtype=torch.float32)``), runs at 1.0-1.6x
(``benchmarks/bench_bias_grads.py``, H100, 2026-12-25: 0.041 against 0.152 ms at 262144 x 192).
A weight gradient of 16-bit operands likewise comes out of its GEMM in fp32 (:func:`mm_into`), where
the 16-bit product would be rounded and then cast by another kernel to the fp32 weight's dtype.
Those forms run where they exist (CUDA, 16-bit operands, an fp32 result asked for); elsewhere the
product in the operands' dtype, then cast (what autograd computes for a Linear under autocast).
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


def fp32_gemm(a: torch.Tensor, b: torch.Tensor, dtype: torch.dtype) -> bool:
    """Whether ``a @ b`` into ``dtype`` comes straight out of one GEMM with an fp32 result."""
    return (dtype == torch.float32 and a.device.type == "cuda" and a.dtype in _SIXTEEN_BIT and b.dtype == a.dtype
            and a.dim() == 2 and b.dim() == 2 and not torch.compiler.is_compiling())


def mm_into(a: torch.Tensor, b: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``a @ b`` of 2-D operands of one dtype, in ``dtype``: fp32 straight from the GEMM for 16-bit
    operands on CUDA (no 16-bit rounding, no cast kernel), else the product in the operands' dtype,
    then cast."""
    if fp32_gemm(a, b, dtype):
        return torch.mm(a, b, out_dtype=torch.float32)
    return (a @ b).to(dtype)


def gemm_sums(t: torch.Tensor, dtype: torch.dtype) -> bool:
    """Whether :func:`column_sums` takes the GEMM form for ``t`` summed into ``dtype``."""
    return fp32_gemm(t, t, dtype) and t.stride(1) == 1 and t.shape[0] > 0


def column_sums(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``t.sum(0, dtype=dtype)`` of a 2-D ``t``: the sum over its rows, one value per column."""
    if gemm_sums(t, dtype):
        return torch.mm(_ones_row(t, t.shape[0]), t, out_dtype=torch.float32)[0]
    return t.sum(0, dtype=dtype)


def channel_sums(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The sum of an ``[N, C, *spatial]`` ``t`` over every dim but the channels, into ``dtype`` (a conv
    bias's gradient): :func:`column_sums` of its ``[tokens, C]`` rows when ``t`` is channels-last; for a
    contiguous ``t``, where the GEMM form applies, its ``[N * C, pixels]`` planes times a ones column."""
    channels = t.shape[1]
    rows = t.movedim(1, -1)
    if rows.is_contiguous():
        return column_sums(rows.reshape(-1, channels), dtype)
    if t.is_contiguous() and t.numel() > 0:
        planes = t.view(t.shape[0] * channels, -1)
        if gemm_sums(planes, dtype):
            sums = torch.mm(planes, _ones_row(t, planes.shape[1]).T, out_dtype=torch.float32).view(-1, channels)
            return sums[0] if sums.shape[0] == 1 else sums.sum(0)
    return t.sum([d for d in range(t.dim()) if d != 1], dtype=dtype)
