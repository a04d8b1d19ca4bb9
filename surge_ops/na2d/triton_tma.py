"""The ``triton-tma`` backend of ``na2d``: the Triton kernels on their Hopper main loop (TMA halo
bands feeding wgmma, ``tma_kernels.py``), forward and backward. It runs where ``tma_refusal``
allows (sm_90+, dilation 1, 16-bit or TF32, TMA-compatible views) and, until it has been timed
against the other backends on a GPU, only when asked for by name."""

from __future__ import annotations

from .._checks import Neighborhood
from . import triton as na2d_triton

NOT_MEASURED = ("the TMA main loop has not yet been timed against the CUDA and gather kernels on a GPU "
                "(docs/kernels.md): it runs only when backend='triton-tma' is asked for")


class TritonTmaBackend(na2d_triton.TritonBackend):
    name = "triton-tma"

    def unsupported(self, q, k, v, nb: Neighborhood, scale) -> str | None:
        return super().unsupported(q, k, v, nb, scale) or na2d_triton.tma_refusal(q, k, v, q, nb)

    def auto_refusal(self, q, *args) -> str | None:
        return super().auto_refusal(q, *args) or NOT_MEASURED

    def forward(self, q, k, v, nb: Neighborhood, scale: float):
        return na2d_triton.forward(q, k, v, nb, scale, main_loop="tma")

    def backward(self, grad_out, q, k, v, out, lse, nb: Neighborhood, scale: float):
        return na2d_triton.backward(grad_out, q, k, v, out, lse, nb, scale, main_loop="tma")


BACKEND = TritonTmaBackend()
