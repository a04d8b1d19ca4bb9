"""The decoder's precision policies in ``SurGe.infer`` (DESIGN section 6, named the same everywhere).

* ``fp32-strict``: no TF32 anywhere;
* ``fp32``: torch's defaults, the paper's and the released model's decoder setting: convolutions on
  TF32 tensor cores (cuDNN), Linear layers and attention in plain fp32;
* ``tf32``: TF32 for matmuls (Linear layers, the fused attention's tensor-core path) and convolutions;
* ``bf16``: the decoder under bf16 autocast (fp32 accumulation, LayerNorm and softmax in fp32).

TF32 is a CUDA feature: on a CPU ``fp32-strict``, ``fp32`` and ``tf32`` compute the same numbers.
The TF32 switches are torch's process-wide flags: ``scope`` sets them around the decoder and puts
the caller's back after, so threads that run ``infer`` with different policies at once would see
each other's.
The default (``decoder_precision=None``) is :data:`DEFAULT_DECODER_PRECISION` for the model's device:
the fastest policy whose quality cost the metrics cannot resolve (docs/cli.md has the measurement).
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Iterator

import torch


@dataclasses.dataclass(frozen=True)
class DecoderPrecision:
    name: str
    matmul_tf32: bool
    cudnn_tf32: bool
    autocast: torch.dtype | None = None

    @contextlib.contextmanager
    def scope(self, device: torch.device) -> Iterator[None]:
        """Runs its block with this policy's TF32 flags (CUDA only; restored after) and autocast
        (bf16, or off whatever the caller's). Autocast's weight-cast cache stays off: a CUDA graph
        capture must not keep casts that outlive the context, and one inference reuses none."""
        with self._tf32_flags(device), torch.autocast(device.type, dtype=self.autocast or torch.bfloat16,
                                                      enabled=self.autocast is not None, cache_enabled=False):
            yield

    @contextlib.contextmanager
    def _tf32_flags(self, device: torch.device) -> Iterator[None]:
        if device.type != "cuda":
            yield
            return
        matmul, cudnn = torch.backends.cuda.matmul, torch.backends.cudnn
        previous = matmul.allow_tf32, cudnn.allow_tf32
        matmul.allow_tf32, cudnn.allow_tf32 = self.matmul_tf32, self.cudnn_tf32
        try:
            yield
        finally:
            matmul.allow_tf32, cudnn.allow_tf32 = previous

    @property
    def element_size(self) -> int:
        """Bytes of one activation element in the decoder."""
        return torch.finfo(self.autocast or torch.float32).bits // 8


DECODER_PRECISIONS: dict[str, DecoderPrecision] = {
    p.name: p
    for p in (
        DecoderPrecision("fp32-strict", matmul_tf32=False, cudnn_tf32=False),
        DecoderPrecision("fp32", matmul_tf32=False, cudnn_tf32=True),
        DecoderPrecision("tf32", matmul_tf32=True, cudnn_tf32=True),
        DecoderPrecision("bf16", matmul_tf32=False, cudnn_tf32=True, autocast=torch.bfloat16),
    )
}

# Per device type: the fastest policy whose cost is below what the metrics resolve (docs/cli.md,
# benchmarks/results/decoder_precision_quality_cpu_2026-12-21: bf16 moves MAE_normal by +0.22 degrees,
# two reported units; tf32 by +0.001). Speed order on an H100: benchmarks/results/decoder_policies_*.
DEFAULT_DECODER_PRECISION: dict[str, str] = {"cuda": "tf32", "cpu": "fp32"}
FALLBACK_DECODER_PRECISION = "fp32"  # other device types: the released model's setting


def decoder_precision(name: str | None, device: torch.device) -> DecoderPrecision:
    """The policy called ``name``, or the device's default for None; ValueError names the choices."""
    if name is None:
        name = DEFAULT_DECODER_PRECISION.get(torch.device(device).type, FALLBACK_DECODER_PRECISION)
    if not isinstance(name, str) or name not in DECODER_PRECISIONS:
        raise ValueError(f"decoder_precision must be one of {list(DECODER_PRECISIONS)} or None (the device's "
                         f"default: {DEFAULT_DECODER_PRECISION}), got {name!r}")
    return DECODER_PRECISIONS[name]
