"""The ``triton`` backend of ``nad_block``: the whole block's forward in two kernels
(``triton_kernels.py``, imported only when it runs: a row kernel writes every token's normalised,
rotated k and v once, the block kernel reads them for its halo); the backward is the split
backend's: it recomputes the block through the two fused ops' backends and runs their backward
kernels."""

from __future__ import annotations

import torch

from .._backend import Backend
from .._limits import LOG2E, MAX_KERNEL, TRITON_BLOCK_WIDTHS as WIDTHS
from .._triton import cdiv, device_refusal, dot_precision, interpreter_refusal, triton_unavailable
from ..na2d.triton import tile_grid
from ..proj_residual_mlp.reference import residual_dtype
from ..qknorm_rope.triton import rope_tables
from .backends import Split

DTYPES = (torch.float32, torch.bfloat16, torch.float16)
# One head's k and v weight slices (2 C x D) sit in shared memory together beside a tile of x; past
# 128 KiB of them no tile of either kernel fits in a Hopper SM's 227 KiB.
MAX_HEAD_WEIGHT_BYTES = 128 * 1024
# backend=None takes this kernel only where it measured faster than the split
# ops: the 512^2 x 64 stage in 16 bits, device time 0.271 against 0.352 ms on an H100 and 0.266 against
# 0.347 on an H200 (bf16, batch 1); at 256^2 x 128 the cards disagree, 0.204 against 0.223 on the H100,
# 0.235 against 0.207 on the H200, so split keeps it (benchmarks/results/nad_block_*,
# docs/kernels.md). fp32 and tf32 have not been measured.
AUTO_MAX_WIDTH = 64
AUTO_DTYPES = (torch.bfloat16, torch.float16)
NOT_MEASURED_FASTER = ("the Triton block measured faster than the split ops only at width <= 64 in bf16/fp16 "
                       "(0.27 against 0.35 ms at 512^2 x 64 on an H100 and an H200); elsewhere "
                       "it runs only when backend='triton' is asked for")


def empty(shape, dtype: torch.dtype, device) -> torch.Tensor:
    """Every buffer this backend allocates (uninitialised: the tests NaN-fill every allocation,
    tests/surge_ops/kernel_checks.py poisoned_allocations, so an element a kernel skips shows)."""
    return torch.empty(shape, dtype=dtype, device=device)


def kernel_weights(weights, compute_dtype: torch.dtype) -> list[torch.Tensor]:
    """The matrices in the compute dtype (rounded once here, as the Linears round them), everything
    else as it is (the kernel reads biases and LayerNorm parameters in fp32)."""
    matrices = ("qkv_weight", "proj_weight", "fc1_weight", "fc2_weight")
    rounded = weights._replace(**{name: getattr(weights, name).to(compute_dtype) for name in matrices})
    return [t.contiguous() for t in rounded]


class TritonBackend(Backend):
    name = "triton"

    kv_tma = False  # the triton-tma backend (triton_tma.py) fetches the key/value halo by TMA

    def __init__(self):
        self.split = Split()

    def unavailable(self) -> str | None:
        return triton_unavailable()

    def unsupported(self, x, weights, cfg) -> str | None:
        C = x.shape[-1]
        head_dim, hidden = C // cfg.heads, weights.fc1_weight.shape[0]
        if C not in WIDTHS:
            return f"width {C} is not one of {WIDTHS}"
        if head_dim < 16:
            return f"head_dim {head_dim} is under 16 (the tensor-core dot's smallest side)"
        if hidden % 16:
            return f"hidden width {hidden} is not a multiple of 16"
        if cfg.compute_dtype not in DTYPES or x.dtype not in DTYPES:
            return f"dtypes {x.dtype} / {cfg.compute_dtype} are not fp32, bf16 or fp16"
        head_weight_bytes = 2 * C * head_dim * cfg.compute_dtype.itemsize
        if head_weight_bytes > MAX_HEAD_WEIGHT_BYTES:
            return (f"one head's k and v weights ({head_weight_bytes // 1024} KiB at width {C}, head_dim {head_dim}, "
                    f"{cfg.compute_dtype}) exceed the {MAX_HEAD_WEIGHT_BYTES // 1024} KiB of shared memory the "
                    "kernels hold them in")
        if max(cfg.nb.kernel_size) > MAX_KERNEL:
            return f"kernel_size {cfg.nb.kernel_size} exceeds {MAX_KERNEL}"
        return device_refusal(x)

    def auto_refusal(self, x, weights, cfg) -> str | None:
        if x.device.type != "cuda":
            return interpreter_refusal(x)
        measured_faster = x.shape[-1] <= AUTO_MAX_WIDTH and cfg.compute_dtype in AUTO_DTYPES
        return None if measured_faster else NOT_MEASURED_FASTER

    def forward(self, x, weights, cfg):
        from . import triton_kernels as tk

        B, X, Y, C = x.shape
        x = x if x.stride(-1) == 1 else x.contiguous()
        out_dtype = residual_dtype(x, cfg.compute_dtype)
        out = empty((B, X, Y, C), out_dtype, x.device)
        if out.numel() == 0:
            return out
        sin, cos = rope_tables(X, Y, C // cfg.heads, cfg.nb, x.device)
        w = kernel_weights(weights, cfg.compute_dtype)
        precision = dot_precision(cfg.compute_dtype)
        kv = empty((B, X, Y, 2 * C), cfg.compute_dtype, x.device)
        tk.nad_block_kv[lambda meta: (cdiv(B * X * Y, meta["BLOCK_M"]),)](
            x, kv, w[0], w[1], w[4], w[5], sin, cos, B * X * Y, X, Y, *x.stride()[:3], cfg.eps,
            C=C, HEADS=cfg.heads, ROPE=cfg.rope, COMPUTE=tk.TL_DTYPES[cfg.compute_dtype],
            DTYPES=str(cfg.compute_dtype), PRECISION=precision,
        )
        (kx, ky), dilation = cfg.nb.kernel_size, cfg.nb.dilation
        kv_desc = kv
        if self.kv_tma:
            from triton.tools.tensor_descriptor import TensorDescriptor

            heads_view = kv.view(B, X, Y, 2 * cfg.heads, C // cfg.heads)
            kv_desc = TensorDescriptor(heads_view, list(heads_view.shape), list(heads_view.stride()),
                                       [1, 1, 1, 1, C // cfg.heads])  # the config's pre-hook sets the box
        tk.nad_block_fwd[tile_grid(X, Y, dilation, B)](
            x, out, kv, kv_desc, *w, sin, cos,
            *x.stride()[:3], *out.stride()[:3], X, Y, *dilation, cfg.scale * LOG2E, cfg.eps,
            C=C, HEADS=cfg.heads, HIDDEN=weights.fc1_weight.shape[0], KX=kx, KY=ky, ROPE=cfg.rope, KV_TMA=self.kv_tma,
            PRECISION=precision, **tk.dtype_arguments(cfg.compute_dtype, out_dtype),
        )
        return out

    def backward(self, grad_out, x, weights, cfg):
        return self.split.backward(grad_out, x, weights, cfg)


BACKEND = TritonBackend()
