"""The ``triton-tma`` backend of ``nad_block``: the Triton block kernel with its key/value halo fetched
in bands by the tensor memory accelerator into a pipelined shared-memory ring for the tensor cores
(``triton_kernels.py``, ``KV_TMA``; the main loop of ``na2d/tma_kernels.py``), the rest of the block
as the ``triton`` backend runs it. sm_90+, dilation 1, 16-bit or TF32. ``backend=None`` takes it where
it would take ``triton``, inside ``surge_ops.device_time_only()``: 0.246 against 0.267 ms of device time at
512^2 x 64, bf16, H100 (``benchmarks/results/nad_block_tma_*``), and more host time a call."""

from __future__ import annotations

import torch

from .._triton import dot_precision, interpreting, tma_unavailable
from ..na2d.triton_tma import HOST_TIME
from .triton import TritonBackend


class TritonTmaBackend(TritonBackend):
    name = "triton-tma"
    host_time = HOST_TIME
    kv_tma = True

    def unavailable(self) -> str | None:
        return tma_unavailable()

    def unsupported(self, x, weights, cfg) -> str | None:
        reason = super().unsupported(x, weights, cfg)
        if reason is not None:
            return reason
        if not interpreting() and not (x.is_cuda and torch.cuda.get_device_capability(x.device)[0] >= 9):
            return "the TMA main loop needs a Hopper (sm_90) or newer GPU"
        if cfg.nb.dilation != (1, 1):
            return f"the TMA main loop runs dilation 1 only, got {cfg.nb.dilation}"
        if cfg.compute_dtype == torch.float32 and dot_precision(cfg.compute_dtype) != "tf32" and not interpreting():
            return "exact fp32 runs FMA dots, not the tensor cores the TMA main loop feeds"
        return None


BACKEND = TritonTmaBackend()
