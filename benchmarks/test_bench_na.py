"""bench_na.py's rows on the CPU (the Triton kernels in the interpreter on small versions of its cases):
every variant's row has its times, its floor, and an error against the torch reference that shows the
kernels computed the same function."""

from __future__ import annotations

import json

from benchmarks import bench_na


def test_smoke_run_rows(tmp_path):
    path = bench_na.main(["--device", "cpu", "--variants", "triton", "torch", "--passes", "fwd", "fwd+bwd",
                          "--dtypes", "fp32", "--iters", "1", "--warmup", "0", "--out", str(tmp_path)])
    rows = json.loads(path.read_text())["rows"]
    assert {(r["case"], r["variant"], r["pass"]) for r in rows} == {
        (case, variant, p) for case in bench_na.SMOKE_CASES for variant in ("triton", "torch") for p in ("fwd", "fwd+bwd")}
    for r in rows:
        assert r["ms"] > 0 and r["floor_ms"] > 0, r
        assert r["rel_err_vs_torch"] < 1e-5, r
