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


def test_a_variant_that_cannot_run_a_case_is_a_row_saying_why(tmp_path, monkeypatch):
    """The cuda variant here: unavailable, then (made available) refusing CPU tensors; either way a
    skipped row with the backend's reason, never the time of the backend the op would fall back to."""
    from surge_ops.na2d.op import dispatcher

    argv = ["--device", "cpu", "--variants", "cuda", "--passes", "fwd", "--dtypes", "fp32", "--iters", "1",
            "--warmup", "0"]
    rows = json.loads(bench_na.main([*argv, "--out", str(tmp_path / "unbuilt")]).read_text())["rows"]
    assert len(rows) == len(bench_na.SMOKE_CASES) and all(r["skipped"] and "ms" not in r for r in rows)
    monkeypatch.setattr(dispatcher.get("cuda"), "unavailable", lambda: None)
    path = bench_na.main([*argv, "--out", str(tmp_path / "built")])
    rows = {r["case"]: r for r in json.loads(path.read_text())["rows"]}
    assert "ms" not in rows["na2d-128-stride-2"] and "tensors are on cpu" in rows["na2d-128-stride-2"]["skipped"]
    assert "no na1d yet" in rows["na1d-4096"]["skipped"]
