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


class CountingCache:
    """A graph cache that 'captures' each new key: lifetime counters, as the real one keeps."""

    def __init__(self):
        self.captures, self.capture_seconds, self.failures, self._keys = 0, {}, {}, []

    def clear(self):
        self._keys = []

    def keys(self):
        return list(self._keys)

    def see(self, key):
        if key not in self._keys:
            self._keys.append(key)
            self.captures += 1
            self.capture_seconds[key] = 0.5


class CountingModel:
    def __init__(self):
        self.graph_cache = CountingCache()

    def token_grid_for(self, height, width, tokens, **options):
        return (height, width)

    def infer(self, image, **options):
        self.graph_cache.see((tuple(image.shape), options["decoder_precision"]))
        self.graph_cache.see("solve")  # shared by every precision, captured again after each clear


def test_each_row_counts_only_its_own_captures():
    model, cpu = CountingModel(), torch.device("cpu")
    images = [torch.zeros(3, 4, 4), torch.zeros(3, 4, 6), torch.zeros(3, 4, 4)]
    first = bench.run_folder(model, images, 36, "bf16", True, cpu)
    second = bench.run_folder(model, images, 36, "tf32", True, cpu)
    for row in (first, second):  # two grids and the solve, each folder after the cache was cleared
        assert row["captures"] == 3 and row["capture_s"] == pytest.approx(1.5) and row["capture_failures"] == 0
    model.graph_cache.failures["x"] = "boom"
    assert bench.run_folder(model, images, 36, "tf32", True, cpu)["capture_failures"] == 0  # an earlier row's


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
