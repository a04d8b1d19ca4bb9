"""One small forward + backward of the CUDA na2d and na2d_qknorm_rope kernels, for compute-sanitizer.

    compute-sanitizer --tool memcheck  python tests/surge_ops/sanitize_na2d.py
    compute-sanitizer --tool racecheck python tests/surge_ops/sanitize_na2d.py

The shapes hit borders, a partial tile, dilation, grouped kv heads and a two-chunk key row (k = 13),
and the fused core runs its forward and gradient pass; it exits non-zero if the extension is missing or a result is not finite.
"""

from __future__ import annotations

import sys

import torch

from surge_ops._checks import neighborhood
from surge_ops.na2d import cuda as na2d_cuda
from surge_ops.qknorm_rope import cuda as fused_cuda


def run_na2d(dtype: torch.dtype, kernel_size, dilation, kv_heads: int) -> None:
    q = torch.randn(1, 19, 17, 2, 64, device="cuda", dtype=dtype)
    k, v = (torch.randn(1, 19, 17, kv_heads, 64, device="cuda", dtype=dtype) for _ in range(2))
    nb = neighborhood(kernel_size, dilation, False, q.shape[1:3])
    out, lse = na2d_cuda.BACKEND.forward(q, k, v, nb, 0.125)
    grads = na2d_cuda.BACKEND.backward(torch.randn_like(out), q, k, v, out, lse, nb, 0.125)
    for t in (out, lse, *grads):
        assert torch.isfinite(t).all()


def run_fused(dtype: torch.dtype, backend: fused_cuda.CudaBackend) -> None:
    qkv = torch.randn(1, 13, 11, 3 * 2 * 32, device="cuda", dtype=dtype)
    params = [torch.randn(32, device="cuda", dtype=dtype) for _ in range(4)]
    nb = neighborhood(5, (1, 2), False, qkv.shape[1:3])
    out, lse = backend.forward(qkv, params, 2, nb, 1e-6, True, 32**-0.5)
    grads = backend.backward(torch.randn_like(out), qkv, params, out, lse, 2, nb, 1e-6, True, 32**-0.5)
    for t in (out, lse, *grads):
        assert torch.isfinite(t).all()


def main() -> int:
    reason = na2d_cuda.BACKEND.unavailable()
    if reason is not None:
        print(f"sanitize_na2d: {reason}", file=sys.stderr)
        return 1
    for dtype in (torch.bfloat16, torch.float32):
        run_na2d(dtype, 9, 1, 2)
        run_na2d(dtype, (13, 5), (1, 3), 1)
        run_fused(dtype, fused_cuda.CudaBackend())
    torch.cuda.synchronize()
    print("sanitize_na2d: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
