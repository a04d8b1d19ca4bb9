"""The ``cuda`` backend of ``na2d``: the compiled kernels in ``csrc/na2d`` (``torch.ops.surge_ops_C``).

bf16/fp16 run on tensor cores (mma.sync, fp32 accumulation). fp32 follows
``torch.backends.cuda.matmul.allow_tf32``, read at every call: allowed, it runs on the tensor cores as
TF32 (operands rounded to nearest); not allowed, the exact FMA kernels run (IEEE fp32).
Tensors are read through their strides; one that is not 16-byte aligned is copied first.

Two backends run the same kernels: ``BACKEND`` takes na2d's plain case (stride 1; a
:class:`~surge_ops._checks.Neighborhood`, inside ``surge_ops::na2d_*``), ``GENERAL`` the 2-D calls with
NATTEN's query stride (a :class:`~surge_ops._checks.Window`, inside ``surge_ops::na_*``; non-causal, no
additional keys/values). The stride's window rule is ``csrc/na2d/window.h``, checked on the host
against the reference (``tests/surge_ops/test_cuda_window_rule.py``) and on a GPU by
``tests/surge_ops/test_na2d_cuda.py::TestStride``. ``backend=None`` takes it before the Triton general
kernels: on an H100 at 128^2, stride 2, bf16, its forward took 0.043 ms of device time against their 0.061
and an eager call 0.11 ms against 0.24 (fwd+bwd 0.22 against 0.20 device, 0.74 against 1.33 wall;
``benchmarks/results/bench_na_nvidia-h100-80gb-hbm3_2026-12-24``).
"""

from __future__ import annotations

import torch

from .._backend import Backend
from .._checks import Neighborhood, Window
from .._extension import cuda_ops, cuda_unavailable
from .._limits import ALIGNMENT_BYTES, MAX_GRID, MAX_KERNEL, NA2D_HEAD_DIMS as HEAD_DIMS  # noqa: F401 (MAX_GRID: users)

DTYPES = (torch.float32, torch.bfloat16, torch.float16)
UNIT_STRIDE = (1, 1)  # the plain case's stride

# What runs the general na2d calls the CUDA kernels refuse.
RUNS_INSTEAD = "the Triton general kernels (backend='triton') or the torch reference run it"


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


def general_refusal(q, v, window: Window, extra_keys) -> str | None:
    """Why the CUDA kernels do not take a general na2d call (any stride; neither causal axes, additional
    keys/values nor a value head dim of its own yet), naming what runs it instead."""
    if v.shape[-1] != q.shape[-1]:
        return (f"the CUDA kernels need value's head_dim to be key's ({q.shape[-1]}), got {v.shape[-1]}; "
                "the torch reference runs it")
    if extra_keys is not None and extra_keys.shape[1] > 0:
        return (f"{extra_keys.shape[1]} additional keys/values are not implemented in the CUDA kernels; "
                f"{RUNS_INSTEAD}")
    reason = neighborhood_refusal(window)
    return None if reason is None else f"{reason}; {RUNS_INSTEAD}"


def allow_tf32() -> bool:
    return bool(torch.backends.cuda.matmul.allow_tf32)


def forward(q, k, v, kernel_size, stride, dilation, scale: float):
    """(out, lse) of ``torch.ops.surge_ops_C.na2d_fwd`` (per-axis pairs; fp32 on TF32 by torch's flag)."""
    q, k, v = aligned(q), aligned(k), aligned(v)
    return cuda_ops().na2d_fwd(q, k, v, list(kernel_size), list(stride), list(dilation), scale, allow_tf32())


def backward(grad_out, q, k, v, out, lse, kernel_size, stride, dilation, scale: float):
    """(dq, dk, dv) of ``torch.ops.surge_ops_C.na2d_bwd``."""
    grad_out, q, k, v, out = (aligned(t) for t in (grad_out, q, k, v, out))
    return cuda_ops().na2d_bwd(grad_out, q, k, v, out, lse, list(kernel_size), list(stride), list(dilation), scale,
                               allow_tf32())


class CudaBackend(Backend):
    """na2d's plain case (``Na2dBackend``)."""

    name = "cuda"

    def unavailable(self) -> str | None:
        return cuda_unavailable()

    def unsupported(self, q, k, v, nb: Neighborhood, scale) -> str | None:
        return tensor_refusal(q, q.shape[-1]) or neighborhood_refusal(nb) or grid_refusal(q.shape[0], q.shape[3])

    def forward(self, q, k, v, nb: Neighborhood, scale: float):
        return forward(q, k, v, nb.kernel_size, UNIT_STRIDE, nb.dilation, scale)

    def backward(self, grad_out, q, k, v, out, lse, nb: Neighborhood, scale: float):
        return backward(grad_out, q, k, v, out, lse, nb.kernel_size, UNIT_STRIDE, nb.dilation, scale)


class CudaStrideBackend(CudaBackend):
    """na2d's general calls the kernels take (``NaBackend``, shaped as the general Triton backend,
    ``na/triton.py``): a 2-D window with any stride, non-causal, no additional keys/values. The
    call-shape refusal comes first, so the reason names what runs the call on any device."""

    def unsupported(self, q, k, v, nb, scale, extra_keys=None, extra_values=None) -> str | None:
        return (general_refusal(q, v, Window.of(nb), extra_keys) or tensor_refusal(q, q.shape[-1])
                or grid_refusal(q.shape[0], q.shape[3]))

    def forward(self, q, k, v, nb, scale: float, extra_keys=None, extra_values=None):
        window = Window.of(nb)
        return forward(q, k, v, window.kernel_size, window.stride, window.dilation, scale)

    def backward(self, grad_out, q, k, v, out, lse, nb, scale: float, extra_keys=None, extra_values=None):
        """(dq, dk, dv), and the additional tokens' (zero-size: n = 0) gradients where they were given."""
        window = Window.of(nb)
        grads = backward(grad_out, q, k, v, out, lse, window.kernel_size, window.stride, window.dilation, scale)
        if extra_keys is None:
            return grads
        return (*grads, torch.zeros_like(extra_keys), torch.zeros_like(extra_values))


BACKEND = CudaBackend()
GENERAL = CudaStrideBackend()
