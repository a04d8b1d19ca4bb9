"""Small versions of the ``bench_pgm.py`` rows, on whatever device is present (pytest-benchmark).

    pytest benchmarks/test_bench_pgm.py --benchmark-only

On a GPU: B = 2, 256 x 256 with an edge mask, every variant that can run. On a CPU: B = 2, 24 x 40
(Triton in its interpreter). Each benchmark also checks its loss and gradient against a float64 run
of the torch reference.
"""

from __future__ import annotations

import pytest
import torch

import surge_ops
from benchmarks import bench_pgm as bench
from benchmarks import harness
from tests.surge_ops.kernel_checks import rel_err

GPU = torch.cuda.is_available()
DEVICE = "cuda" if GPU else "cpu"
SHAPE = (2, 256, 256) if GPU else (2, 24, 40)


@pytest.mark.parametrize("variant", bench.VARIANTS)
def test_pgm_forward_backward(benchmark, variant):
    if variant == "compile" and not GPU:
        pytest.skip("torch.compile of the reference is timed on GPUs only")
    reason = bench.unavailable(variant)
    if reason is not None:
        pytest.skip(f"{variant}: {reason}")
    pred, gt, valid, edge = bench.make_inputs(SHAPE, torch.float32, True, device=DEVICE)
    step = bench.step_fn(variant, pred, gt, valid, edge)

    def call():
        grad = step()
        harness.synchronize(DEVICE)
        return grad

    grad = benchmark.pedantic(call, rounds=5, warmup_rounds=1, iterations=1)
    ref_pred = pred.detach().double().requires_grad_()
    ref_loss = surge_ops.pgm_loss(ref_pred, gt.double(), valid, edge, backend="torch")
    assert float(ref_loss) > 0, "the inputs must have counted pairs"
    (ref_grad,) = torch.autograd.grad(ref_loss, ref_pred)
    loss = surge_ops.pgm_loss(pred, gt, valid, edge, backend="torch" if variant in ("eager", "compile") else variant)
    assert abs(float(loss) - float(ref_loss)) <= 1e-5 * abs(float(ref_loss))
    assert rel_err(grad, ref_grad) < 1e-5
