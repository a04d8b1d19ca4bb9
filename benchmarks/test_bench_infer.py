"""``bench_infer.py`` on a CPU with the tiny model: every row, grids counted as infer buckets them."""

from __future__ import annotations

import json

import pytest
import torch

from benchmarks import bench_infer as bench
from surge.inference import bucket_aspect_ratio
from surge.models.encoder import token_grid


def test_folder_rows_on_the_cpu(tmp_path):
    rows = bench.main(["--scale", "tiny", "--device", "cpu", "--images", "4", "--tokens", "36",
                       "--precisions", "bf16", "--out", str(tmp_path)])
    assert [(r["precision"], r["cuda_graphs"]) for r in rows] == [("bf16", True), ("bf16", False)]
    sizes = [(h // 16, w // 16) for h, w in bench.PHOTO_SIZES[:4]]  # 480 x 640 and 768 x 1024 share a grid
    for row in rows:
        assert row["grids"] == len({token_grid(36, w / h) for h, w in sizes}) == 3  # a CPU captures nothing, buckets nothing
        assert row["captures"] == 0 and row["first_ms"] > 0 and row["steady_ms"] > 0 and row["images"] == 4
    saved = json.loads(next(tmp_path.glob("infer_graphs_cpu_*.json")).read_text())
    assert len(saved["rows"]) == 2 and next(tmp_path.glob("infer_graphs_cpu_*.md")).exists()


def test_arguments_are_checked(capsys):
    with pytest.raises(SystemExit):
        bench.main(["--images", "1"])
    assert "--images must be >= 2" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        bench.main(["--help"])
    assert exit_.value.code == 0 and "Examples:" in capsys.readouterr().out


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_graphs_replay_faster_than_eager_on_the_gpu(tmp_path):
    rows = bench.main(["--scale", "tiny", "--images", "12", "--tokens", "36", "--precisions", "bf16", "--out", str(tmp_path)])
    graphs, eager = rows
    sizes = [(h // 16, w // 16) for h, w in bench.PHOTO_SIZES]
    assert graphs["grids"] == len({token_grid(36, bucket_aspect_ratio(w / h)) for h, w in sizes})
    assert graphs["captures"] == graphs["grids"] + 1 and graphs["capture_failures"] == 0  # + the focal / shift solve
    assert graphs["steady_ms"] < eager["steady_ms"]
