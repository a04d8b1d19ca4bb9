"""What each training step reads: a pure function of (seed, step), so every process agrees on the
batch and a resumed run reads exactly what the interrupted one would have.

For step s, ``plan_step`` draws (from a generator seeded by ``(seed, s)``) the image size and the
encoder token budget of the token-budget schedule and, for each of the global batch's slots, a data
source (by weight; only ``cooldown`` sources in the final cooldown phase) and a sample in it. Process r
of w takes slots ``[r B/w, (r+1) B/w)`` and splits them into micro-batches.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch

from surge.data.moge_format import MoGeBenchmark
from surge.data.synthetic import SyntheticDataset

from surge import validation as check

from .config import DataConfig, DataSource, image_sides

__all__ = ["StepPlan", "plan_step", "build_source", "load_micro_batch", "slot_seed"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StepPlan:
    step: int
    height: int
    width: int
    num_tokens: int
    slots: tuple[tuple[int, int], ...]  # (source index, sample index) per global batch slot


def slot_seed(seed: int, step: int, slot: int) -> int:
    """A 63-bit seed for one sample of one step (its loss's random patches)."""
    return int(np.random.SeedSequence([seed, step, slot, 7]).generate_state(1, np.uint64)[0] % (2**63))


def plan_step(data: DataConfig, lengths: list[int], seed: int, step: int, total_steps: int,
              batch_size: int, cooldown_start: int) -> StepPlan:
    check.sequence("lengths", lengths, check.at_least(1), length=len(data.sources))
    check.integer_at_least("batch_size", batch_size, 1)
    check.integer_at_least("step", step, 0)
    check.integer_at_least("seed", seed, 0)
    rng = np.random.default_rng([seed, step])
    aspect = math.exp(rng.uniform(math.log(data.aspect_ratio_range[0]), math.log(data.aspect_ratio_range[1])))
    high_res = step >= total_steps - int(round(data.high_res_fraction * total_steps))
    if high_res:
        area = rng.uniform(*data.high_res_area)
        tokens = int(rng.integers(data.high_res_tokens[0], data.high_res_tokens[1] + 1))
    else:
        area, tokens = data.image_area, data.num_tokens
    height, width = image_sides(area, aspect, data.size_multiple)
    weights = np.array([s.weight * (s.cooldown or step < cooldown_start) for s in data.sources], dtype=float)
    if weights.sum() <= 0:  # no cooldown source configured: keep the full mix
        weights = np.array([s.weight for s in data.sources], dtype=float)
    choice = rng.choice(len(data.sources), size=batch_size, p=weights / weights.sum())
    samples = [int(rng.integers(0, lengths[c])) for c in choice]
    return StepPlan(step, height, width, tokens, tuple(zip(choice.tolist(), samples)))


def build_source(source: DataSource, **read_options):
    """The data set of a (checked) source; one without a single sample is refused by name."""
    source.validate()
    data = _open_source(source, **read_options)
    if len(data) == 0:
        raise check.InvalidValue("path", "holds no samples", source.path or source.name)
    return data


def _open_source(source: DataSource, **read_options):
    if source.kind == "synthetic":
        data = SyntheticDataset(source.num_scenes, seed=source.seed)
        data.label_type = source.label_type
        return data
    return MoGeBenchmark(source.path, on_error="skip", label_type=source.label_type, name=source.name, **read_options)


def _sample_with_fallback(dataset, index: int, height: int, width: int) -> dict:
    """A broken sample (logged by its reader) is replaced by the next readable one."""
    for offset in range(len(dataset)):
        sample = dataset.sample((index + offset) % len(dataset), height, width)
        if sample is not None:
            return sample
    raise RuntimeError(f"no readable sample in data source {getattr(dataset, 'name', dataset)!r}")


def _check_labels(sample: dict, where: str) -> dict:
    points, mask = sample["points"], sample["mask"]
    bad = mask & ~torch.isfinite(points).all(-1)
    if bool(bad.any()):
        log.warning("%s: %d non-finite label points inside the valid mask; treated as invalid", where, int(bad.sum()))
        sample = dict(sample, mask=mask & ~bad)
    return sample


def load_micro_batch(plan: StepPlan, sources: list, slots: range, seed: int) -> dict:
    """Stacks the samples of ``slots`` (global slot numbers) of a step into one batch."""
    samples = []
    for slot in slots:
        source_index, sample_index = plan.slots[slot]
        sample = _sample_with_fallback(sources[source_index], sample_index, plan.height, plan.width)
        samples.append(_check_labels(sample, f"step {plan.step} slot {slot}"))
    return {
        "image": torch.stack([s["image"] for s in samples]),
        "points": torch.stack([s["points"] for s in samples]),
        "mask": torch.stack([s["mask"] for s in samples]),
        "intrinsics": torch.stack([s["intrinsics"] for s in samples]),
        "label_types": [s["label_type"] for s in samples],
        "seeds": [slot_seed(seed, plan.step, slot) for slot in slots],
    }
