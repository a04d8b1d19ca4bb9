"""What every kernel test compares with: relative error against a reference, the tolerances, and
the one way the tests poison allocations (:func:`poisoned_allocations`)."""

from __future__ import annotations

import contextlib

import pytest
import torch

from ..torch_flags import torch_flags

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


# The Triton fused core's LayerNorm parameter gradients, against a float64 reference: sums over every
# token of products that largely cancel, so the bf16 roundings inside the attention backward (P and dS
# enter the dots in bf16) weigh more in them than in any one element: seen up to 1.003e-2 on small CPU
# maps; allowed 2e-2. (The CUDA tests compare 16-bit runs with a reference in the same dtype and keep
# TOLERANCE for these gradients too.)
PARAMETER_TOLERANCE = {torch.float32: 1e-5, torch.bfloat16: 2e-2}
FUSED_GRADS = ("dqkv", "dq_weight", "dq_bias", "dk_weight", "dk_bias")


TF32_EPS = 2.0**-10  # machine epsilon of TF32's 10-bit mantissa


def fused_grad_errors(grads, ref_grads, rope: bool, tf32: bool = False) -> dict[str, float]:
    """rel_err of each gradient of na2d_qknorm_rope; checks the one gradient that is zero in exact math."""
    errors = {}
    for name, g, r in zip(FUSED_GRADS, grads, ref_grads):
        if name == "dk_bias" and not rope:
            # Without RoPE a shared key bias shifts every score of a query equally: its true gradient
            # is zero, so only its size relative to the weight gradient is meaningful. What is left is
            # the rounding of P and dS to the input dtype (Triton, 2 x 13 x 17 x 2 heads, D = 64, k = 7:
            # |dk_bias| / |dk_weight| = 3.9e-3 bf16, 5.4e-4 fp16, 3.2e-7 fp32, i.e. about eps / 2; CUDA
            # on TF32, H100: 4.1e-4, TF32's eps / 2.4).
            eps = TF32_EPS if tf32 else torch.finfo(g.dtype).eps
            bound = max(4 * eps, 1e-5)
            ratio = (g.double().norm() / grads[3].double().norm()).item()
            assert ratio <= bound, f"dk_bias should vanish without RoPE: |dk_bias| / |dk_weight| = {ratio:.2e}"
            continue
        errors[name] = rel_err(g, r)
    return errors


def assert_fused_within(errors: dict[str, float], dtype: torch.dtype, parameter_tolerance=PARAMETER_TOLERANCE,
                        tf32: bool = False) -> None:
    for name, error in errors.items():
        table = parameter_tolerance if name in FUSED_GRADS[1:] else TOLERANCE
        limit = TF32_TOLERANCE if tf32 else table[dtype]
        assert error < limit, (name, errors)


def matmul_tf32(allowed: bool):
    """torch.backends.cuda.matmul.allow_tf32 = allowed inside the block, restored after it."""
    return torch_flags(torch.backends.cuda.matmul, allow_tf32=allowed)


def relu_kink_clearance(z: torch.Tensor, margin: float = 0.02) -> torch.Tensor:
    """The smallest shift of each ReLU unit's bias (columns of the float64 pre-activations ``z``,
    [tokens, units]) that puts every pre-activation at least ``margin`` from 0. ReLU's derivative jumps
    there: two correct 16-bit computations whose pre-activations differ by a rounding (about 1e-3) can
    put a unit on either side of it, and one flipped unit moves its token's gradient by a whole row.

    A shift d works when -d lies in a gap of the column's sorted values at least ``margin`` from both
    sides (below the smallest, between two, above the largest): the answer is the point of those gaps
    nearest 0, found for every column at once (a stage-sized map has 262144 tokens)."""
    ordered = z.sort(dim=0).values
    infinite = torch.full_like(ordered[:1], float("inf"))
    low, high = torch.cat([-infinite, ordered + margin]), torch.cat([ordered - margin, infinite])
    nearest = torch.minimum(torch.maximum(torch.zeros_like(low), low), high)  # of each gap, to 0
    distance = torch.where(low <= high, nearest.abs(), infinite)
    return -nearest.gather(0, distance.argmin(dim=0, keepdim=True))[0]


@contextlib.contextmanager
def poisoned_allocations():
    """The tests' one allocation-poisoning mechanism: inside the block every uninitialised allocation
    (``torch.empty`` & co. in Python, ``at::empty`` in the CUDA extension, whichever backend or
    reference makes it) comes back NaN-filled (integers: their largest value), so an output element a
    kernel forgets to write fails the comparison. It is torch's own (``fill_uninitialized_memory``,
    which acts under ``use_deterministic_algorithms``, here with ``warn_only``: an op without a
    deterministic version warns instead of raising); both settings are restored after the block."""
    previous = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
                torch.utils.deterministic.fill_uninitialized_memory)
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.utils.deterministic.fill_uninitialized_memory = True
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])
        torch.utils.deterministic.fill_uninitialized_memory = previous[2]


@pytest.fixture
def poisoned():
    """The test runs inside :func:`poisoned_allocations` (modules make it autouse with their own fixture)."""
    with poisoned_allocations():
        yield


@pytest.fixture(autouse=True)
def poisoned_and_strict():
    """Every allocation NaN-filled (:func:`poisoned_allocations`); fp32 runs without TF32."""
    with poisoned_allocations(), matmul_tf32(False):
        yield
