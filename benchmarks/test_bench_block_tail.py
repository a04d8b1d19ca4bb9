"""Small versions of the ``bench_block_tail.py`` rows, on whatever device is present (pytest-benchmark).

    pytest benchmarks/test_bench_block_tail.py --benchmark-only

On a GPU: the 256^2 x 128 stage in bf16; on a CPU: a 16 x 16 map of width 32 (Triton in its
interpreter). Each benchmark checks the fused output against the float64 module chain.
"""

from __future__ import annotations

import json

import pytest
import torch

from benchmarks import bench_block_tail as bench
from benchmarks import harness
from tests.surge_ops.kernel_checks import TOLERANCE, rel_err

GPU = torch.cuda.is_available()
DEVICE = torch.device("cuda" if GPU else "cpu")
SIDE, WIDTH = (256, 128) if GPU else (16, 32)
DTYPE = torch.bfloat16 if GPU else torch.float32


@pytest.mark.parametrize("variant", bench.VARIANTS)
def test_block_tail_forward(benchmark, variant):
    reason = bench.unavailable(variant, DEVICE)
    if reason is not None:
        pytest.skip(f"{variant}: {reason}")
    torch.manual_seed(0)
    module = bench.BlockTail(WIDTH).to(DEVICE, DTYPE).eval()
    attn, x = (torch.randn(1, SIDE, SIDE, WIDTH, device=DEVICE, dtype=DTYPE) for _ in range(2))
    fn = bench.variant_fn(variant, module)

    def call():
        with torch.no_grad():
            out = fn(attn, x)
        harness.synchronize(DEVICE)
        return out

    out = benchmark.pedantic(call, rounds=3, warmup_rounds=1, iterations=1)
    with torch.no_grad():
        want = module.double()(attn.double(), x.double())
    assert out.shape == x.shape and rel_err(out, want) < TOLERANCE[DTYPE]


@pytest.mark.slow
def test_script_end_to_end(tmp_path):
    """The command line: every requested variant is a row (timed or skipped with a reason), floors set."""
    variants = ["chain", "torch", "compile"] + ([] if bench.unavailable("triton", DEVICE) else ["triton"])
    path = bench.main(["--device", DEVICE.type, "--stages", f"{SIDE}x{WIDTH}", "--dtypes", "fp32",
                       "--variants", *variants, "--iters", "2", "--warmup", "1", "--out", str(tmp_path)])
    rows = json.loads(path.read_text())["rows"]
    assert [(r["pass"], r["variant"]) for r in rows] == [(p, v) for p in ("fwd", "fwd+bwd") for v in variants]
    for row in rows:
        assert row["floor_ms"] > 0 and row["chain_bytes_floor_ms"] > row["bytes_floor_ms"]
        assert ("ms" in row and row["rel_err_vs_chain"] < 1e-5) or row.get("skipped")
    assert path.with_suffix(".md").exists()
