"""Triton helpers shared by the kernels: casts and dots that behave the same on the GPU and in
Triton's CPU interpreter. Import only where Triton is installed (the kernel modules)."""

from __future__ import annotations

import os

import triton
import triton.language as tl

INTERPRET = os.environ.get("TRITON_INTERPRET") == "1"
# Two workarounds for Triton's interpreter (seen with Triton 3.9), compiled out on the GPU: its tl.dot
# multiplies bf16/fp16 operands wrongly (products of 16-bit floats are exact in fp32, so an fp32 dot
# of the upcast operands is the same math), and it truncates fp32 -> bf16 instead of rounding to nearest.
INTERPRETER_FIXES = tl.constexpr(INTERPRET)


@triton.jit
def to_dtype(x, dtype: tl.constexpr):
    """x cast to dtype, rounding to nearest even as the GPU does."""
    if INTERPRETER_FIXES:
        if dtype == tl.bfloat16:
            bits = x.to(tl.float32).to(tl.uint32, bitcast=True)
            bits = (bits + 0x7FFF + ((bits >> 16) & 1)) & 0xFFFF0000
            x = bits.to(tl.float32, bitcast=True)
    return x.to(dtype)


@triton.jit
def dot(a, b, PRECISION: tl.constexpr):
    """a @ b accumulated in fp32; PRECISION ("ieee" / "tf32") matters for fp32 operands only."""
    if INTERPRETER_FIXES:
        result = tl.dot(a.to(tl.float32), b.to(tl.float32), input_precision="ieee")
    else:
        result = tl.dot(a, b, input_precision=PRECISION)
    return result
