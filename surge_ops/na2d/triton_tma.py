"""The ``triton-tma`` backend of ``na2d``: the Triton kernels on their Hopper main loop (TMA halo
bands feeding wgmma, ``tma_kernels.py``), forward and backward. It runs where ``tma_refusal``
allows (sm_90+, dilation 1, 16-bit or TF32, TMA-compatible views): when asked for by name, and by
``backend=None`` inside ``surge_ops.device_time_only()`` (``HOST_TIME`` says why)."""

from __future__ import annotations

from .._checks import Neighborhood
from .._dispatch import HostTimeRefusal
from .._triton import tma_unavailable
from . import triton as na2d_triton

HOST_TIME = HostTimeRefusal(
    "the TMA main loop takes about half the CUDA kernels' device time at the NAD stages (forward 0.081 against "
    "0.154 ms at 512^2 x 1 bf16, H200) but more host time a call (its tensor descriptors and Triton's launch: "
    "0.15-0.18 against 0.02-0.04 ms for an eager call at 32^2), so backend=None takes it only inside "
    "surge_ops.device_time_only(), where calls are captured and replayed (a CUDA graph: SurGe.infer's); "
    "name it to use it elsewhere")


class TritonTmaBackend(na2d_triton.TritonBackend):
    name = "triton-tma"
    host_time = HOST_TIME

    def unavailable(self) -> str | None:
        return tma_unavailable()

    def unsupported(self, q, k, v, nb: Neighborhood, scale) -> str | None:
        return super().unsupported(q, k, v, nb, scale) or na2d_triton.tma_refusal(q, k, v, q, nb)

    def forward(self, q, k, v, nb: Neighborhood, scale: float):
        return na2d_triton.forward(q, k, v, nb, scale, main_loop="tma")

    def backward(self, grad_out, q, k, v, out, lse, nb: Neighborhood, scale: float):
        return na2d_triton.backward(grad_out, q, k, v, out, lse, nb, scale, main_loop="tma")


BACKEND = TritonTmaBackend()
