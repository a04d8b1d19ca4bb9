"""Where the Triton kernels can run, shared by every op's ``triton`` backend."""

from __future__ import annotations

import importlib.util
import os

import torch

from ._dispatch import cached
from ._limits import NA2D_HEAD_DIMS

# What the Triton attention kernels (na2d's and the general ones) take: the table's na2d head dims
# (powers of two for tl.arange, at least 16, the tensor-core dot's smallest side), and these dtypes.
HEAD_DIMS = NA2D_HEAD_DIMS
DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET") == "1"


def dot_precision(dtype: torch.dtype) -> str:
    """fp32 stays IEEE fp32 unless the user allowed TF32 for matmuls."""
    if dtype == torch.float32 and torch.backends.cuda.matmul.allow_tf32 and not interpreting():
        return "tf32"
    return "ieee"


def cdiv(a: int, b: int) -> int:
    return -(-a // b)


@cached
def triton_unavailable() -> str | None:
    if importlib.util.find_spec("triton") is None:
        return "triton is not installed (pip install triton)"
    if not interpreting() and not torch.cuda.is_available():
        return "torch sees no CUDA device (set TRITON_INTERPRET=1 to run the Triton kernels on the CPU, slowly)"
    return None


def tma_refusal_here() -> str | None:
    """Why the Hopper main loop's kernels (host tensor descriptors fed to TMA loads) cannot run in this
    process (``tma_unavailable``, computed once)."""
    reason = triton_unavailable()
    if reason is None and importlib.util.find_spec("triton.tools.tensor_descriptor") is None:
        import triton

        reason = (f"triton {triton.__version__} has no host tensor descriptors (triton.tools.tensor_descriptor), "
                  "which the TMA main loop is written against")
    return reason


tma_unavailable = cached(tma_refusal_here)


def device_refusal(t: torch.Tensor) -> str | None:
    """Why a Triton kernel cannot run on ``t``'s device in this process, or None."""
    if t.device.type == "cuda":
        return None
    if t.device.type == "cpu" and interpreting():
        return None
    if t.device.type == "cpu":
        return "CPU tensors run the Triton kernels only under TRITON_INTERPRET=1"
    return f"the Triton kernels do not run on {t.device.type} tensors"


def interpreter_refusal(t: torch.Tensor) -> str | None:
    """Triton's CPU interpreter is orders of magnitude slower than the torch reference: it runs only
    when ``backend="triton"`` is asked for by name (tests), never by automatic selection."""
    if t.device.type == "cpu":
        return "CPU tensors would run Triton's interpreter, which runs only when backend='triton' is requested"
    return None
