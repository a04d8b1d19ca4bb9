"""The ``triton`` backend of ``proj_residual_mlp``: fused forward and backward (``triton_kernels.py``,
imported only when it runs). The forward stores no hidden; the backward recomputes it from the saved
``attn`` and ``x``, and at the wide stages writes it (with its gradient) once for the two weight
gradient matmuls (STORE_HIDDEN_FROM_WIDTH)."""

from __future__ import annotations

import torch

from .._backend import Backend
from .._limits import TRITON_BLOCK_WIDTHS as WIDTHS
from .._reductions import column_sums, mm_into
from .._triton import cdiv, device_refusal, dot_precision, interpreter_refusal, triton_unavailable
from .reference import proj_residual_mlp_reference_backward, residual_dtype

DTYPES = (torch.float32, torch.bfloat16, torch.float16)
# From this width on, the row kernel writes h and d z and the fc1 / fc2 weight gradients are two
# matmuls: the weight kernel, which recomputes both per hidden slice, re-reads y and the incoming
# gradient hidden / BLOCK_H times (32 at C = 256) and repeats half the backward's arithmetic.
STORE_HIDDEN_FROM_WIDTH = 128


def empty(shape, dtype: torch.dtype, device) -> torch.Tensor:
    """Every buffer this backend allocates (uninitialised: the tests NaN-fill every allocation,
    tests/surge_ops/kernel_checks.py poisoned_allocations, so an element a kernel skips shows)."""
    return torch.empty(shape, dtype=dtype, device=device)


def row_grid(M: int):
    """One program per BLOCK_M rows."""
    return lambda meta: (cdiv(M, meta["BLOCK_M"]),)


def kernel_weights(weights, compute_dtype: torch.dtype) -> list[torch.Tensor]:
    """The weights as the kernels take them: the three matrices in the compute dtype, the biases as
    they are (the kernels add them in fp32). The kernels would round the matrices to the compute dtype
    as they load them, to the same values; rounding them here first (9 C^2 elements, once a call)
    keeps every dot operand load in one dtype, the form whose backward has run clean on an H100
    (bf16 weights), where bf16 compute on fp32 weights hit an illegal address in the row kernel's
    autotuning (Triton 3.6, 2^18 tokens x 64 channels; docs/kernels.md)."""
    matrices = {name: getattr(weights, name).to(compute_dtype) for name in ("proj_weight", "fc1_weight", "fc2_weight")}
    return [t.contiguous() for t in weights._replace(**matrices)]


def rows_of(t: torch.Tensor) -> torch.Tensor:
    """``t`` as ``[M, C]`` rows with a unit last stride (a view when it already is one)."""
    flat = t.reshape(-1, t.shape[-1])
    return flat if flat.stride(-1) == 1 else flat.contiguous()


class TritonBackend(Backend):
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
            w = kernel_weights(weights, compute_dtype)
            tk.proj_residual_mlp_fwd[row_grid(M)](
                a, xr, out, *w, M, a.stride(0), xr.stride(0), out.stride(0),
                C=C, HIDDEN=weights.fc1_weight.shape[0], PRECISION=dot_precision(compute_dtype),
                **tk.dtype_arguments(compute_dtype, out_dtype),
            )
        return out.view(x.shape)

    def backward(self, grad_out, attn, x, weights, compute_dtype):
        from . import triton_kernels as tk

        a, xr, g = rows_of(attn), rows_of(x), rows_of(grad_out)
        M, C = xr.shape
        hidden = weights.fc1_weight.shape[0]
        if M == 0:
            return proj_residual_mlp_reference_backward(grad_out, attn, x, weights, compute_dtype)
        # d y in the stream's dtype: when x is narrower (bf16 x, fp32 compute), proj's gradients must
        # see d y before it is rounded to x's dtype, as in the chain.
        d_a, d_y = empty((M, C), attn.dtype, x.device), empty((M, C), residual_dtype(x, compute_dtype), x.device)
        y_c = empty((M, C), compute_dtype, x.device)
        store_hidden = C >= STORE_HIDDEN_FROM_WIDTH
        # without STORE_HIDDEN the kernel never touches h and d z: any tensor serves as their pointers
        h, d_z = (empty((M, hidden), compute_dtype, x.device) for _ in range(2)) if store_hidden else (y_c, y_c)
        # the weight gradients' operands in the compute dtype, written by the row kernel beside d y
        # (not cast by two more kernels); where g or d y is in it already, itself
        store_g_c, store_d_y_c = g.dtype != compute_dtype, d_y.dtype != compute_dtype
        g_c = empty((M, C), compute_dtype, x.device) if store_g_c else g
        d_y_c = empty((M, C), compute_dtype, x.device) if store_d_y_c else d_y
        w = kernel_weights(weights, compute_dtype)
        shapes = dict(C=C, HIDDEN=hidden, PRECISION=dot_precision(compute_dtype))
        tk.proj_residual_mlp_bwd_rows[row_grid(M)](
            a, xr, g, d_a, d_y, y_c, g_c if store_g_c else y_c, d_y_c if store_d_y_c else y_c, h, d_z, *w[:5], M,
            a.stride(0), xr.stride(0), g.stride(0), d_a.stride(0), d_y.stride(0), y_c.stride(0), h.stride(0),
            STORE_HIDDEN=store_hidden, STORE_G_C=store_g_c, STORE_D_Y_C=store_d_y_c,
            **tk.dtype_arguments(compute_dtype, residual_dtype(x, compute_dtype)), **shapes,
        )
        sum_dtype = torch.promote_types(compute_dtype, torch.float32)
        # the weight gradients in their weights' dtypes straight from the GEMM where it can (mm_into)
        if store_hidden:  # the reference's formulas on the stored hidden
            fc_grads = (mm_into(d_z.T, y_c, weights.fc1_weight.dtype), column_sums(d_z, sum_dtype),
                        mm_into(g_c.T, h, weights.fc2_weight.dtype))
        else:
            fc_grads = self._fc_weight_grads(y_c, g_c, w, M, C, hidden, dict(shapes, COMPUTE=tk.TL_DTYPES[compute_dtype]))
        # proj's weight and the biases: C-wide maps, plain torch (the reference's formulas)
        grads = (d_a.view(attn.shape), d_y.view(x.shape), mm_into(d_y_c.T, a.to(compute_dtype), weights.proj_weight.dtype),
                 column_sums(d_y_c, sum_dtype), *fc_grads, column_sums(g_c, sum_dtype))
        return tuple(grad.to(t.dtype) for grad, t in zip(grads, (attn, x, *weights)))

    @staticmethod
    def _fc_weight_grads(y_c, g_c, w, M, C, hidden, constants):
        """(d fc1_w, d fc1_b, d fc2_w) from the weight kernel: fp32 partials over row chunks, summed."""
        from . import triton_kernels as tk

        block_m, block_h, warps = tk.weight_grad_tiles(C, hidden)
        chunks, rows_per_chunk = row_chunks(M, block_m, hidden // block_h, y_c.device)
        partial_w1 = empty((chunks, hidden, C), torch.float32, y_c.device)
        partial_b1 = empty((chunks, hidden), torch.float32, y_c.device)
        partial_w2 = empty((chunks, C, hidden), torch.float32, y_c.device)
        tk.proj_residual_mlp_bwd_weights[(chunks, hidden // block_h)](
            y_c, g_c, w[2], w[3], w[4], partial_w1, partial_b1, partial_w2, M, rows_per_chunk, y_c.stride(0),
            g_c.stride(0), BLOCK_M=block_m, BLOCK_H=block_h, num_warps=warps, **constants,
        )
        return partial_w1.sum(0), partial_b1.sum(0), partial_w2.sum(0)


def row_chunks(M: int, block_m: int, slices: int, device: torch.device) -> tuple[int, int]:
    """(chunks, rows per chunk) for the weight-gradient kernel: about four programs per SM in all
    (chunks x hidden slices), each chunk a whole number of row tiles."""
    sms = torch.cuda.get_device_properties(device).multi_processor_count if device.type == "cuda" else 2
    wanted = max(1, min(cdiv(M, block_m), 4 * sms // slices))
    rows = cdiv(cdiv(M, wanted), block_m) * block_m
    return cdiv(M, rows), rows


BACKEND = TritonBackend()
