"""The ``bench_nad_block.py`` command line end to end, and its floor counts against a direct count.

On a GPU: the 256^2 x 128 stage; on a CPU: an 8 x 12 map of width 32 (Triton in its interpreter).
"""

from __future__ import annotations

import json

import torch

from benchmarks import bench_nad_block as bench
from benchmarks.roofline import FUSED_TILE, fused_block_cost, halo_tokens

GPU = torch.cuda.is_available()
DEVICE = torch.device("cuda" if GPU else "cpu")
SIDE, WIDTH, HEAD_DIM, KERNEL = (256, 128, 64, 9) if GPU else (12, 32, 16, 5)


def test_script_end_to_end(tmp_path):
    """Every requested variant is a row (timed, or skipped with a reason), floors set, errors small."""
    variants = ["chain", "split", "torch"] + ([] if bench.unavailable("triton", DEVICE) else ["triton"])
    path = bench.main(["--device", DEVICE.type, "--stages", f"{SIDE}x{WIDTH}", "--dtypes", "fp32", "--passes", "fwd",
                       "--variants", *variants, "--head-dim", str(HEAD_DIM), "--kernel", str(KERNEL),
                       "--iters", "1", "--warmup", "0", "--out", str(tmp_path)])
    rows = json.loads(path.read_text())["rows"]
    assert [r["variant"] for r in rows] == variants
    for row in rows:
        assert row["floor_ms"] > 0 and row["floor_ms"] == max(row["bytes_floor_ms"], row["flops_floor_ms"])
        assert ("ms" in row and row["rel_err_vs_chain"] < 1e-5) or row.get("skipped")
    assert path.with_suffix(".md").exists()


def test_halo_count_matches_the_windows():
    """The recomputed halo is the union of each 8 x 8 tile's windows, counted here key by key."""
    side, kernel = 21, 9

    def start(i):
        return min(max(i - kernel // 2, 0), side - kernel)

    total = 0
    for tx in range(0, side, FUSED_TILE[0]):
        for ty in range(0, side, FUSED_TILE[1]):
            keys = {(x, y) for qx in range(tx, min(tx + 8, side)) for qy in range(ty, min(ty + 8, side))
                    for x in range(start(qx), start(qx) + kernel) for y in range(start(qy), start(qy) + kernel)}
            total += len(keys)
    assert halo_tokens(side, side, kernel) == total


def test_floor_counts_bytes_once_and_the_halo_flops():
    side, width = 32, 64
    cost = fused_block_cost(side, width, 64, 9, element=2)
    tokens, hidden = side * side, 4 * width
    weights = 3 * width * width + 3 * width + 4 * 64 + width * width + width + 2 * width * hidden + hidden + width
    assert cost["bytes"] == (2 * tokens * width + weights) * 2
    halo = halo_tokens(side, side, 9)
    assert cost["flops"] == tokens * (4 * width**2 + 4 * width * hidden + 4 * 81 * width) + halo * 4 * width**2
    assert cost["kernel_flops"] > cost["flops"]  # the dense tile x halo scores do more than the windows need
