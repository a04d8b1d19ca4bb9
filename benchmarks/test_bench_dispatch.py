"""``bench_dispatch.py`` end to end on a tiny map: every path of both ops runs and gives a result.

    pytest benchmarks/test_bench_dispatch.py
"""

from __future__ import annotations

import json

import pytest
import torch

from benchmarks import bench_dispatch as bench
from surge_ops.na2d import op as na2d_op
from surge_ops.qknorm_rope import op as fused_op

PATHS = ("backend", "public (inference)", "custom op", "public (grad)", "public fwd+bwd", "custom op fwd+bwd")


@pytest.fixture
def restore_dispatchers():
    saved = [dict(d._backends) for d in (na2d_op.dispatcher, fused_op.dispatcher)]
    yield
    for d, backends in zip((na2d_op.dispatcher, fused_op.dispatcher), saved):
        d._backends.clear()
        d._backends.update(backends)


@pytest.mark.parametrize("stub", [True, False])
def test_every_path_is_timed(tmp_path, stub, restore_dispatchers):
    device = "cuda" if torch.cuda.is_available() else "cpu"
    args = ["--device", device, "--iters", "20", "--side", "12", "--out", str(tmp_path)]
    bench.main([*args, "--stub"] if stub else [*args, "--backend", "torch"])
    (result,) = tmp_path.glob("dispatch_*.json")
    rows = json.loads(result.read_text())["rows"]
    assert [(r["op"], r["path"]) for r in rows] == [(op, p) for op in ("na2d", "na2d_qknorm_rope") for p in PATHS]
    assert all(r["host_us"] > 0 for r in rows)
    assert {r["backend"] for r in rows} == {"stub" if stub else "torch"}


def test_several_backends_and_their_profiles(tmp_path, restore_dispatchers):
    """--backends times each in turn; --profile adds each one's cProfile top list to the markdown."""
    args = ["--device", "cpu", "--iters", "20", "--side", "12", "--out", str(tmp_path), "--backends", "torch", "auto",
            "--dtype", "bf16", "--head-dim", "16", "--profile", "5"]
    bench.main(args)
    (result,) = tmp_path.glob("dispatch_*.json")
    data = json.loads(result.read_text())
    names = [r["backend"] for r in data["rows"]]
    assert names[:len(PATHS)] == ["torch"] * len(PATHS) and len(names) == 4 * len(PATHS)
    assert data["dtype"] == "bf16" and data["head_dim"] == 16
    text = result.with_suffix(".md").read_text()
    assert text.count("top 5 by own time") == 2 * 2 * 2 and "tottime" in text


def test_launch_paths_each_get_their_rows(tmp_path, restore_dispatchers):
    bench.main(["--device", "cpu", "--iters", "20", "--side", "12", "--stub", "--triton-launch", "cached", "triton",
                "--out", str(tmp_path)])
    (result,) = tmp_path.glob("dispatch_*.json")
    rows = json.loads(result.read_text())["rows"]
    assert [r["triton_launch"] for r in rows] == ["cached"] * 12 + ["triton"] * 12


def test_decoder_forwards_alternate_the_launch_paths(tmp_path):
    bench.main(["--device", "cpu", "--decoder", "--decoder-scale", "tiny", "--decoder-size", "64", "--decoder-blocks", "2",
                "--decoder-calls", "1", "--triton-launch", "cached", "triton", "--out", str(tmp_path)])
    (result,) = tmp_path.glob("dispatch_decoder_*.json")
    rows = json.loads(result.read_text())["rows"]
    assert {(r["op"].split()[0], r["triton_launch"]) for r in rows} == {
        (name, launch) for name in ("NAD", "ConvStack-L") for launch in ("cached", "triton")}
    assert all(0 < r["host_ms"] <= r["wall_ms"] for r in rows)
    nad, conv = (next(r for r in rows if r["op"].startswith(name)) for name in ("NAD", "ConvStack-L"))
    assert nad["surge_ops_calls"] > 0 == conv["surge_ops_calls"]  # NAD's attention; ConvStack-L has none
    assert nad["casts"] > 0 and conv["casts"] > 0  # the inputs' casts (the weights' are cached)
    assert nad["torch_ops"] > nad["casts"] and conv["torch_ops"] > conv["casts"]


def test_decoder_forwards_alternate_the_weight_cast_modes(tmp_path):
    bench.main(["--device", "cpu", "--decoder", "--decoder-scale", "tiny", "--decoder-size", "64", "--decoder-blocks", "1",
                "--decoder-calls", "1", "--weight-casts", "cached", "autocast", "--profile", "4", "--out", str(tmp_path)])
    markdown = next(tmp_path.glob("dispatch_decoder_*.md")).read_text()
    for label in ("NAD", "ConvStack-L"):
        for by in ("own time", "time inside"):
            assert f"{label} eager forward (cached launch, cached casts): top 4 by {by} over 10 calls" in markdown
    (result,) = tmp_path.glob("dispatch_decoder_*.json")
    rows = {(r["op"].split()[0], r["weight_casts"]): r for r in json.loads(result.read_text())["rows"]}
    assert set(rows) == {(name, casts) for name in ("NAD", "ConvStack-L") for casts in ("cached", "autocast")}
    for name in ("NAD", "ConvStack-L"):
        # autocast recasts every weight and bias each forward; cached, only the inputs are cast
        cached, autocast = rows[name, "cached"], rows[name, "autocast"]
        assert 0 < cached["casts"] < autocast["casts"]
        assert autocast["torch_ops"] - cached["torch_ops"] >= autocast["casts"] - cached["casts"]


def test_decoder_training_steps_are_timed_counted_and_profiled(tmp_path):
    """--decoder-pass train: each decoder's training step (its backward and AdamW included) in place of
    the forward; it dispatches more than the forward does, and every parameter gets its gradient."""
    argv = ["--device", "cpu", "--decoder", "--decoder-scale", "tiny", "--decoder-size", "64", "--decoder-blocks", "1",
            "--decoder-calls", "1", "--out", str(tmp_path)]
    bench.main(argv + ["--profile", "3", "--decoder-pass", "train"])
    (result,) = tmp_path.glob("dispatch_decoder_*.json")
    steps = json.loads(result.read_text())
    assert steps["decoder_pass"] == "train"
    markdown = next(tmp_path.glob("dispatch_decoder_*.md")).read_text()
    assert "NAD training step (cached launch, cached casts): top 3 by own time over 10 calls" in markdown
    for path in tmp_path.iterdir():
        path.unlink()
    bench.main(argv)
    (result,) = tmp_path.glob("dispatch_decoder_*.json")
    forwards = {r["op"].split()[0]: r for r in json.loads(result.read_text())["rows"]}
    for row in steps["rows"]:
        name = row["op"].split()[0]
        assert row["path"] == "training step" and forwards[name]["path"] == "eager forward"
        assert row["torch_ops"] > 2 * forwards[name]["torch_ops"]
        assert 0 < row["host_ms"] <= row["wall_ms"]

