"""Zero-shot evaluation of a model on benchmark folders (``surge eval``) or held-out synthetic scenes.

The model's forward output is its affine-invariant point map; the metrics align it themselves
(scale + shift), so evaluation needs neither the recovered focal nor the shift. Reported per data set
and as the mean over data sets: AbsRel_glob, AbsRel_loc (data with instance masks), MAE_normal,
depth AbsRel and delta1, points delta1, under the metrics' ``protocol`` (``surge.metrics.PROTOCOLS``:
``"moge"`` reproduces MoGe's published evaluation, ``"surge"`` is this project's own).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tqdm import tqdm

from surge.data.moge_format import INDEX_FILE, MoGeBenchmark
from surge.data.synthetic import SyntheticDataset
from surge.metrics import DEFAULT_PROTOCOL, MetricAccumulator, evaluate_sample, get_protocol

from surge import validation as check

from .config import DataSource

__all__ = ["evaluate_model", "find_benchmarks", "sources_for_eval"]


def find_benchmarks(root: str | Path, **read_options) -> list[MoGeBenchmark]:
    """``root`` itself if it is a benchmark folder, else each sub-folder that is one (sorted)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"data folder {root} does not exist")
    if (root / INDEX_FILE).is_file():
        return [MoGeBenchmark(root, on_error="skip", **read_options)]
    found = [MoGeBenchmark(p, on_error="skip", **read_options) for p in sorted(root.iterdir()) if (p / INDEX_FILE).is_file()]
    if not found:
        raise FileNotFoundError(f"{root}: neither a benchmark folder (no {INDEX_FILE}) nor a folder of benchmark folders")
    return found


def sources_for_eval(sources: list[DataSource], **read_options) -> list:
    datasets = []
    for source in sources:
        if source.kind == "synthetic":
            data = SyntheticDataset(source.num_scenes, seed=source.seed)
            data.name = source.name
            datasets.append(data)
        else:
            datasets.append(MoGeBenchmark(source.path, on_error="skip", name=source.name, **read_options))
    return datasets


@torch.no_grad()
def predict_points(model, image: torch.Tensor, num_tokens: int) -> torch.Tensor:
    device = next(model.parameters()).device
    return model(image[None].to(device), num_tokens=num_tokens)["points"][0].float().cpu()


def evaluate_model(
    model,
    datasets: list,
    *,
    num_tokens: int,
    max_samples: int | None = None,
    align_resolution: int = 64,
    size: tuple[int, int] | None = None,
    progress: bool = True,
    protocol: str = DEFAULT_PROTOCOL,
) -> dict[str, dict[str, float]]:
    """Per-dataset and mean metrics under ``protocol``; ``size`` resamples every sample to (height, width) first."""
    check.integer_at_least("num_tokens", num_tokens, 1)
    check.optional(check.integer_at_least, "max_samples", max_samples, 1)
    check.integer_at_least("align_resolution", align_resolution, 1)
    if size is not None:
        check.sequence("size", size, check.at_least(1), length=2)
    check.boolean("progress", progress)
    get_protocol(protocol)  # a bad name fails before the first forward
    was_training = model.training
    model.eval()
    accumulator = MetricAccumulator()
    try:
        for data in datasets:
            name = getattr(data, "name", type(data).__name__)
            count = len(data) if max_samples is None else min(len(data), max_samples)
            for index in tqdm(range(count), desc=f"eval {name}", disable=not progress, leave=False):
                sample = data.sample(index, *(size or (None, None)))
                if sample is None:
                    continue  # logged by the reader
                pred = predict_points(model, sample["image"], num_tokens)
                metrics = evaluate_sample(pred, sample["points"], sample["mask"], sample.get("instances"), align_resolution, protocol)
                accumulator.add(name, metrics)
    finally:
        model.train(was_training)
    return accumulator.report()
