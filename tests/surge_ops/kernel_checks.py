"""What every kernel test compares with: relative error against a reference, and the tolerances."""

from __future__ import annotations

import pytest
import torch

# ||out - ref|| / ||ref||: fp32 without TF32 lands far under 1e-5; bf16/fp16 operands (8/11 mantissa bits)
# between 1e-3 and 1e-2.
# The NAD decoder's attention stages for a 512 x 512 image: (map side, heads), D = 64, k = 9.
NAD_STAGES = [(32, 16), (64, 8), (128, 4), (256, 2), (512, 1)]

TOLERANCE = {torch.float32: 1e-5, torch.bfloat16: 1e-2, torch.float16: 5e-3}
# fp32 inputs on TF32 tensor cores: operands keep 10 mantissa bits (unit roundoff 2^-11). The lower
# bound tells a TF32 run from an exact one, so a test of the TF32 path fails if exact kernels ran.
TF32_TOLERANCE = 5e-3
TF32_EXACT_BELOW = 1e-5


def rel_err(actual: torch.Tensor, expected: torch.Tensor) -> float:
    actual, expected = actual.double(), expected.double()
    assert not actual.isnan().any(), "NaN in the output: an element was never written"
    return ((actual - expected).norm() / expected.norm()).item()


@pytest.fixture(autouse=True)
def poisoned_and_strict(monkeypatch):
    """The CUDA extension NaN-fills every buffer it allocates; fp32 runs without TF32."""
    monkeypatch.setenv("SURGE_OPS_CUDA_POISON", "1")
    previous = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32 = previous
