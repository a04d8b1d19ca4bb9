"""``ablation_budget.py``: the op counter, the linear extrapolation in the batch, the estimate's sum, the
calibration against the committed H100 rows, and one smoke-scale measurement end to end."""

from __future__ import annotations

import json
import random

import pytest
import torch

from benchmarks import ablation_budget as budget
from surge.ablation.runs import DataSpec, plan_runs
from surge.ablation.scales import SMOKE
from surge.ablation.variants import VARIANTS
from tests.seeding import fresh_seed
from tests.surge.threads import one_thread  # noqa: F401  (autouse)


def test_op_counter_counts_aten_ops_and_stops_while_paused():
    x = torch.randn(3, 4)
    counter = budget.OpCounter()
    with counter:
        y = (x * 2).sum()
        with counter.pause():
            x + 1
            x.t()
        y.exp()
    assert (counter.ops, counter.custom) == (3, 0)


def test_counts_are_extrapolated_linearly_in_the_batch():
    rng = random.Random(fresh_seed())
    keys = ("ops", "custom", "matmul", "conv", "data_cpu_s")
    fixed, per_sample = ({k: rng.uniform(1, 100) for k in keys} for _ in range(2))
    at = {b: {k: fixed[k] + b * per_sample[k] for k in keys} for b in (1, 3)}
    got = budget.at_batch(at[1], at[3], 1, 3, 16)
    assert got == pytest.approx({k: fixed[k] + 16 * per_sample[k] for k in keys})


def test_step_estimate_is_host_ops_plus_data_plus_flops_at_the_rates():
    m = {"ops": 1000, "custom": 10, "data_cpu_s": 0.01, "matmul": 2e12, "conv": 8e12}
    calibration = {"c_op": 1e-5, "c_custom": 3e-5}
    rates = {"float32": 50e12, "tf32": 400e12}
    expected = (1000 + budget.OPTIMIZER_LAUNCHES) * 1e-5 + 10 * 3e-5 + 0.01 + 2e12 / 50e12 + 8e12 / 400e12
    assert budget.gpu_step_seconds(m, calibration, rates) == pytest.approx(expected)


def test_calibration_reproduces_the_committed_forwards():
    path = budget.RESULTS / budget.CALIBRATION
    c = budget.calibrate(path)
    tf32 = json.loads(path.read_text())["ceilings"]["tf32_tflops"] * 1e12
    for name, counts in c["counts"].items():
        predicted = counts["ops"] * c["c_op"] + counts["custom"] * c["c_custom"] + counts["flops"] / tf32
        assert predicted >= counts["seconds"] * 0.999  # c_custom is floored at c_op: never an under-estimate
        assert predicted == pytest.approx(counts["seconds"], rel=0.1)
    assert 1e-6 < c["c_op"] < 1e-4


@pytest.mark.slow
def test_smoke_scale_measurement_end_to_end():
    run = plan_runs([VARIANTS["nad"]], SMOKE.with_overrides(seeds=1), DataSpec(), budget.Path("/nonexistent"))[0]
    small, large = budget.measure_step(run, 1), budget.measure_step(run, 2)
    assert large["ops"] > small["ops"] > 0 and large["custom"] >= small["custom"] > 0
    assert large["matmul"] > small["matmul"] > 0 and small["cpu_step_s"] > 0 and small["eval_ops"] > 0
