"""The ``triton`` backend of ``proj_residual_mlp``: a fused forward (``triton_kernels.py``, imported
only when it runs); the backward recomputes the block tail with torch matmuls (the reference's),
so training saves no hidden activation either."""

from __future__ import annotations

import torch

from .._triton import device_refusal, interpreter_refusal, triton_unavailable
from .reference import proj_residual_mlp_reference_backward, residual_dtype

WIDTHS = (16, 32, 64, 128, 256)
DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def dot_precision(compute_dtype: torch.dtype) -> str:
    return "tf32" if compute_dtype == torch.float32 and torch.backends.cuda.matmul.allow_tf32 else "ieee"


def empty(shape, dtype: torch.dtype, device) -> torch.Tensor:
    """The output buffer (tests poison it with NaN)."""
    return torch.empty(shape, dtype=dtype, device=device)


def rows_of(t: torch.Tensor) -> torch.Tensor:
    """``t`` as ``[M, C]`` rows with a unit last stride (a view when it already is one)."""
    flat = t.reshape(-1, t.shape[-1])
    return flat if flat.stride(-1) == 1 else flat.contiguous()


class TritonBackend:
    name = "triton"

    def unavailable(self) -> str | None:
        return triton_unavailable()

    def unsupported(self, attn, x, weights, compute_dtype) -> str | None:
        C, hidden = x.shape[-1], weights.fc1_weight.shape[0]
        if C not in WIDTHS:
            return f"width {C} is not one of {WIDTHS} (wider stages are compute-bound: cuBLAS runs them)"
        if hidden % 16:
            return f"hidden width {hidden} is not a multiple of 16"
        if compute_dtype not in DTYPES or x.dtype not in DTYPES:
            return f"dtypes {x.dtype} / {compute_dtype} are not fp32, bf16 or fp16"
        return device_refusal(x)

    def auto_refusal(self, attn, x, weights, compute_dtype) -> str | None:
        if compute_dtype == torch.float32 and dot_precision(compute_dtype) == "ieee" and x.device.type == "cuda":
            return "exact fp32 Linear layers are compute-bound, and cuBLAS's SGEMM outruns Triton's FMA dot"
        return interpreter_refusal(x)

    def forward(self, attn, x, weights, compute_dtype):
        from . import triton_kernels as tk

        a, xr = rows_of(attn), rows_of(x)
        M, C = xr.shape
        out_dtype = residual_dtype(x, compute_dtype)
        out = empty((M, C), out_dtype, x.device)
        if M:
            w = [t.contiguous() for t in weights]
            grid = lambda meta: (triton_cdiv(M, meta["BLOCK_M"]),)  # noqa: E731
            tk.proj_residual_mlp_fwd[grid](
                a, xr, out, *w, M, a.stride(0), xr.stride(0), out.stride(0),
                C=C, HIDDEN=weights.fc1_weight.shape[0], COMPUTE=tk.TL_DTYPES[compute_dtype],
                OUT_DTYPE=tk.TL_DTYPES[out_dtype], PRECISION=dot_precision(compute_dtype),
            )
        return out.view(x.shape)

    def backward(self, grad_out, attn, x, weights, compute_dtype):
        return proj_residual_mlp_reference_backward(grad_out, attn, x, weights, compute_dtype)


def triton_cdiv(a: int, b: int) -> int:
    return -(-a // b)


BACKEND = TritonBackend()
