"""``bench_bias_grads.py``: each way of summing a 16-bit gradient's columns into fp32 against the
float64 sum, on whatever device is present, and the script's result file."""

from __future__ import annotations

import json

import pytest
import torch

from benchmarks import bench_bias_grads as bench

DEVICE = torch.device("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.parametrize("way", list(bench.column_sum_ways(1)))
@pytest.mark.parametrize("rows, cols", [(3 * 1024, 48), (1000, 24)])  # chunked and not (1000 rows: no whole chunk)
def test_every_way_sums_the_columns(way, rows, cols):
    reason = bench.unavailable(way, DEVICE, torch.bfloat16)
    if reason:
        pytest.skip(reason)
    t = torch.randn(rows, cols, device=DEVICE).to(torch.bfloat16)
    got = bench.column_sum_ways(1024)[way](t)
    exact = t.double().sum(0)
    assert got.shape == (cols,)
    # fp32 accumulation and result: float32 rounding; mm-16bit rounds the result to bf16
    tolerance = 2**-8 if way == "mm-16bit" else 1e-5
    assert ((got.double() - exact).abs() <= tolerance * exact.abs().clamp_min(1.0)).all()
    if way != "mm-16bit":
        assert got.dtype == torch.float32


def test_script_writes_each_row_with_its_error(tmp_path):
    path = bench.main(["--device", DEVICE.type, "--shapes", "2048x32", "--ways", "sum", "chunked", "mm",
                       "--iters", "2", "--out", str(tmp_path)])
    rows = json.loads(path.read_text())["rows"]
    assert [r["way"] for r in rows] == ["sum", "chunked", "mm"]
    timed = [r for r in rows if "skipped" not in r]
    assert len(timed) >= 2 and all(r["rel_err"] < 1e-5 for r in timed)
    assert path.with_suffix(".md").exists()


def test_a_bad_shape_is_refused_by_name():
    with pytest.raises(SystemExit):
        bench.main(["--device", "cpu", "--shapes", "64-by-8"])
