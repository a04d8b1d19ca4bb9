"""The ``triton-tma`` backend of ``na2d_qknorm_rope``: a LayerNorm + RoPE row pass over q and k, then
the na2d kernels' Hopper main loop (``na2d/tma_kernels.py``), forward and backward. Where it runs and
why it is not yet chosen automatically: ``na2d/triton_tma.py``."""

from __future__ import annotations

from .._checks import Neighborhood
from .._triton import tma_unavailable
from ..na2d import triton as na2d_triton
from ..na2d.triton_tma import HOST_TIME
from .triton import TritonBackend, split_heads


class TritonTmaBackend(TritonBackend):
    host_time = HOST_TIME

    def __init__(self):
        super().__init__(main_loop="tma")

    def unavailable(self) -> str | None:
        return tma_unavailable()

    def unsupported(self, qkv, norm_params, heads, nb: Neighborhood, eps, rope, scale) -> str | None:
        reason = super().unsupported(qkv, norm_params, heads, nb, eps, rope, scale)
        if reason is not None or qkv.dim() != 4:
            return reason
        q, k, v = split_heads(qkv.contiguous() if qkv.stride(-1) != 1 else qkv, heads)
        return na2d_triton.tma_refusal(q, k, v, q, nb)


BACKEND = TritonTmaBackend()
