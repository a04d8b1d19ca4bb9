"""The test helpers that decide what a kernel test compares: checked against brute force."""

from __future__ import annotations

import pytest
import torch

from .kernel_checks import relu_kink_clearance


def brute_force_clearance(column: torch.Tensor, margin: float) -> float:
    """Every shift that can be the smallest (0, or one that puts a value exactly ``margin`` from 0), tried."""
    candidates = sorted([0.0, *(-column - margin).tolist(), *(-column + margin).tolist()], key=abs)
    return next(d for d in candidates if (column + d).abs().min() >= margin * (1 - 1e-9))


@pytest.mark.parametrize("tokens, units", [(1, 1), (7, 3), (200, 5)])
@pytest.mark.parametrize("spread", [0.01, 1.0])  # tight: every column needs a shift; wide: most need none
def test_relu_kink_clearance_is_the_smallest_shift_that_clears_every_value(tokens, units, spread):
    z = torch.randn(tokens, units, dtype=torch.float64) * spread
    margin = 0.02
    shifts = relu_kink_clearance(z, margin)
    assert shifts.shape == (units,) and shifts.dtype == z.dtype
    assert ((z + shifts).abs().min(dim=0).values >= margin * (1 - 1e-9)).all()
    for shift, column in zip(shifts.tolist(), z.T):
        assert abs(shift) == pytest.approx(abs(brute_force_clearance(column, margin)), abs=1e-12)
