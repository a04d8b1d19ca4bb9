"""pipeline_depth.py: the table it prints from each depth's bench_na2d rows, and its argument checks."""

from __future__ import annotations

import pytest

from benchmarks import pipeline_depth


def rows(scale: float, stage: str = "512^2x1"):
    return [{"stage": stage, "dtype": "bf16", "pass": "fwd", "gpu_ms": 0.154 * scale, "floor_ms": 0.0455},
            {"stage": stage, "dtype": "bf16", "pass": "fwd+bwd", "gpu_ms": 0.9 / scale, "floor_ms": 0.136},
            {"stage": stage, "dtype": "fp32", "pass": "fwd", "gpu_ms": None, "floor_ms": 0.105}]  # a failed row


def test_summary_puts_every_depth_beside_the_floor_and_names_the_best():
    table = pipeline_depth.summary({3: rows(1.0), 5: rows(0.8), 4: rows(0.9)})
    by_pass = {row["pass"]: row for row in table}
    assert set(by_pass) == {"fwd", "fwd+bwd"}  # the failed row has no time at any depth
    fwd = by_pass["fwd"]
    assert [k for k in fwd if k.startswith("depth")] == ["depth 3 ms", "depth 4 ms", "depth 5 ms"]
    assert fwd["depth 5 ms"] == pytest.approx(0.154 * 0.8) and fwd["floor_ms"] == 0.0455
    assert fwd["best depth"] == 5 and by_pass["fwd+bwd"]["best depth"] == 3
    assert "| depth 3 ms |" in pipeline_depth.markdown_table(table)


def test_depths_outside_the_kernels_bound_are_refused():
    with pytest.raises(SystemExit):
        pipeline_depth.main(["--depths", "3", "9"])


def test_header_names_the_card_the_date_the_command_and_the_commit():
    env = {"card": "NVIDIA H100 80GB HBM3", "date": "2026-12-14", "commit": "abc1234", "torch": "2.11", "driver": "580"}
    text = pipeline_depth.header(env, ["--depths", "3", "4"])
    assert "NVIDIA H100 80GB HBM3 (2026-12-14" in text
    assert "`python3 benchmarks/pipeline_depth.py --depths 3 4` at commit abc1234" in text
