"""Linear and conv layers whose backward, under 16-bit autocast on a GPU, takes its parameter gradients
in fp32 straight from GEMMs.

Autograd differentiates an autocast Linear through its casts: the weight's gradient is a 16-bit
GEMM, rounded, then cast to the fp32 weight by a second kernel; the bias's is torch's ``sum(0)`` of
the 16-bit output gradient (3-11x its bytes over the copy bandwidth at the decoder's shapes), again
rounded and cast; the input's, when the input was fp32, another 16-bit GEMM and cast. In a bf16 NAD
training step at 512 px those bias sums alone took 1.1 ms of device time (49 of them, H100 profile,
2026-12-25). Here each of the three gradients is one GEMM with an fp32 result
(``surge_ops._reductions``: ``mm_into``, and ``column_sums`` for the bias, a GEMM with a ones row):
no 16-bit rounding of a gradient, no cast kernel, and the sum at about its bytes' time.

A conv (:func:`conv`) keeps cuDNN's input and weight gradients (``convolution_backward``, what
autograd calls, the weight's still rounded to 16 bits and cast) and takes only its bias gradient as a
GEMM (``channel_sums``): autograd's is torch's sum over ``N, H, W``, the largest single cost of a bf16
ConvStack-L training step (38 of them, 1.4 ms of its 10 ms, H200 profile, 2026-12-25).

The forward is the autocast Linear's: the same casts, the same GEMM, the same output; the backward
keeps what autograd keeps (the input and the weight, in the compute dtype). It runs only where it
pays (:func:`applies`: CUDA, 16-bit autocast, fp32 weights, autograd recording, not under
``torch.compile``, which fuses the backward its own way); everywhere else the layer is ``F.linear``.
:func:`enabled` turns it off for a block (autograd then differentiates every layer, as torch does).
"""

from __future__ import annotations

import contextlib
from typing import Iterator, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from surge_ops._autocast import compute_dtype_of
from surge_ops._reductions import _SIXTEEN_BIT, channel_sums, column_sums, mm_into

_DEVICE_TYPES = ("cuda",)  # where the fp32-result GEMMs exist (tests widen it to run the math on a CPU)
_state = {"enabled": True}


@contextlib.contextmanager
def enabled(on: bool = True) -> Iterator[None]:
    """Turns this backward on or off inside the block (on by default)."""
    if not isinstance(on, bool):
        raise TypeError(f"on must be a bool, got {on!r}")
    previous, _state["enabled"] = _state["enabled"], on
    try:
        yield
    finally:
        _state["enabled"] = previous


def applies(x: Tensor, weight: Tensor, bias: Tensor | None) -> bool:
    """Whether :func:`linear` differentiates this call (else ``F.linear`` under autocast is the layer)."""
    if not (torch.is_grad_enabled() and weight.requires_grad and _state["enabled"]) or x.dim() < 2:
        return False
    if x.device.type not in _DEVICE_TYPES or weight.dtype != torch.float32:
        return False
    if bias is not None and bias.dtype != torch.float32:
        return False
    return compute_dtype_of(x) in _SIXTEEN_BIT and not torch.compiler.is_compiling()


def linear(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """``F.linear(x, weight, bias)`` under the active autocast, with the backward described above."""
    # the function sees [tokens, features] rows and returns a tensor of its own, which callers may
    # modify in place (a ReLU MLP does); the view back to x's shape is autograd's
    rows = _AutocastLinear.apply(x.reshape(-1, x.shape[-1]), weight, bias, compute_dtype_of(x))
    return rows.view(*x.shape[:-1], weight.shape[0])


def _cast_and_save(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, dtype: torch.dtype):
    """x, weight and bias cast to ``dtype`` as autocast casts them; x's and weight's casts and the
    three dtypes saved for the backward (what autograd keeps for an autocast layer)."""
    x_c, w_c = x.to(dtype), weight.to(dtype)
    ctx.save_for_backward(x_c, w_c)
    ctx.dtypes = (x.dtype, weight.dtype, None if bias is None else bias.dtype)
    return x_c, w_c, None if bias is None else bias.to(dtype)


def _saved(ctx, grad: Tensor):
    """(x cast, weight cast, the output gradient in their dtype, the dtypes of x, weight and bias)."""
    x_c, w_c = ctx.saved_tensors
    return x_c, w_c, grad.to(w_c.dtype), ctx.dtypes


class _AutocastLinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, dtype: torch.dtype) -> Tensor:
        """``x``: ``[tokens, in_features]``."""
        with torch.autocast(x.device.type, enabled=False):
            return F.linear(*_cast_and_save(ctx, x, weight, bias, dtype))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):
        x_c, w_c, g, (x_dtype, weight_dtype, bias_dtype) = _saved(ctx, grad)
        d_x = d_weight = d_bias = None
        if ctx.needs_input_grad[0]:
            d_x = mm_into(g, w_c, x_dtype)
        if ctx.needs_input_grad[1]:
            d_weight = mm_into(g.T, x_c, weight_dtype)
        if bias_dtype is not None and ctx.needs_input_grad[2]:
            d_bias = column_sums(g, torch.float32).to(bias_dtype)
        return d_x, d_weight, d_bias, None


class ConvGeometry(NamedTuple):
    """``torch.convolution``'s arguments beside the tensors (integer padding: a padding mode other
    than zeros is applied to the input first, as ``nn.Conv2d`` does)."""

    stride: tuple[int, ...]
    padding: tuple[int, ...]
    dilation: tuple[int, ...]
    transposed: bool
    output_padding: tuple[int, ...]
    groups: int


def conv(x: Tensor, weight: Tensor, bias: Tensor | None, geometry: ConvGeometry) -> Tensor:
    """``torch.convolution(x, weight, bias, *geometry)`` under the active autocast (a batched ``x``),
    with the backward described above."""
    return _AutocastConv.apply(x, weight, bias, compute_dtype_of(x), geometry)


class _AutocastConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, dtype: torch.dtype,
                geometry: ConvGeometry) -> Tensor:
        ctx.geometry = geometry
        with torch.autocast(x.device.type, enabled=False):
            return torch.convolution(*_cast_and_save(ctx, x, weight, bias, dtype), *geometry)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):
        x_c, w_c, g, (x_dtype, weight_dtype, bias_dtype) = _saved(ctx, grad)
        d_x = d_weight = d_bias = None
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            mask = [ctx.needs_input_grad[0], ctx.needs_input_grad[1], False]
            d_x, d_weight, _ = torch.ops.aten.convolution_backward(g, x_c, w_c, None, *ctx.geometry, mask)
            d_x = None if d_x is None else d_x.to(x_dtype)
            d_weight = None if d_weight is None else d_weight.to(weight_dtype)
        if bias_dtype is not None and ctx.needs_input_grad[2]:
            d_bias = channel_sums(g, torch.float32).to(bias_dtype)
        return d_x, d_weight, d_bias, None, None
