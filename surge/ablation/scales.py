"""The two sizes an ablation runs at. Every variant of an ablation gets the same scale: the same steps,
batch, image size, token budget, learning-rate schedule and (per seed) data order.

``smoke``: two steps of a tiny model (three decoder stages) on 32 x 32 images; checks the harness on
the CPU in CI, not the science. ``full``: the largest run that fits both ablations with their seeds into about 25
minutes of one H100 (docs/ablation.md says how it was chosen).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

__all__ = ["Scale", "SCALES", "SMOKE", "FULL"]


@dataclass(frozen=True)
class Scale:
    name: str
    # model: a DINOv2-style ViT (random init) and decoders of widths ``widths``
    encoder: dict[str, Any]
    intermediate_layers: int
    widths: tuple[int, ...]
    depth: int
    head_dim: int
    kernel_size: int
    vit_head_depth: int
    # budget
    steps: int
    batch_size: int
    seeds: int
    image_side: int
    num_tokens: int
    train_scenes: int
    decoder_lr: float
    backbone_lr: float
    # None: the paper's schedule scaled to ``steps`` (``paper_schedule``)
    schedule: dict[str, Any] | None
    # losses: L_glob and L_loc terms (LossTerm fields); the surface term comes from the variant
    loss_terms: dict[str, dict[str, Any]]
    # held-out evaluation: scenes, alignment grid, held-out points along training (the last is the final one)
    eval_scenes: int
    eval_align_resolution: int
    eval_points: int
    checkpoint_every: int
    # threads that load (render) the next step's batch while the current one trains
    num_workers: int = 0
    min_instance_area: int = 50
    log_every: int = 10

    def with_overrides(self, **changes) -> "Scale":
        """A copy with some budget fields changed (``steps``, ``batch_size``, ``seeds``, ...)."""
        unknown = [k for k in changes if k not in self.__dataclass_fields__]
        if unknown:
            raise ValueError(f"unknown scale field(s) {unknown}; known: {sorted(self.__dataclass_fields__)}")
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def lr_schedule(self) -> dict[str, Any]:
        return dict(self.schedule) if self.schedule is not None else paper_schedule(self.steps)

    def eval_steps(self) -> list[int]:
        """The steps after which the held-out scenes are evaluated: ``eval_points`` of them, evenly
        spaced on checkpoint steps (a resumed run never retrains past one), the last one ``steps``."""
        every = max(1, self.checkpoint_every)
        points = max(1, self.eval_points)
        steps = {max(every, round(self.steps * (i + 1) / points / every) * every) for i in range(points - 1)}
        return sorted({s for s in steps if s < self.steps} | {self.steps})


PAPER_STEPS = 120_000


def paper_schedule(steps: int, min_warmup: int = 20) -> dict[str, Any]:
    """The paper's schedule (1000 warmup steps with the backbone frozen, 1000 of backbone warmup,
    rsqrt timescale 2400, 10 % cooldown, all of 120k steps) in proportion to ``steps``; the warmups
    take at least ``min_warmup`` steps (Adam needs a few to settle)."""
    warmup = max(min_warmup, round(steps * 1000 / PAPER_STEPS))
    return {"warmup_steps": warmup, "backbone_frozen_steps": warmup, "backbone_warmup_steps": warmup,
            "timescale": max(1, round(steps * 2400 / PAPER_STEPS)), "cooldown_fraction": 0.1}


SMOKE = Scale(
    name="smoke",
    encoder={"embed_dim": 24, "depth": 1, "num_heads": 2},
    intermediate_layers=1,
    widths=(16, 8, 8),
    depth=1,
    head_dim=8,
    kernel_size=3,
    vit_head_depth=1,
    steps=2,
    batch_size=2,
    seeds=2,
    image_side=32,
    num_tokens=12,
    train_scenes=4,
    decoder_lr=3e-3,
    backbone_lr=3e-3,
    schedule={"warmup_steps": 1, "backbone_frozen_steps": 1, "backbone_warmup_steps": 1, "timescale": 2,
              "cooldown_fraction": 0.25},
    loss_terms={"glob": {"kind": "glob", "align_resolution": 8},
                "loc4": {"kind": "loc", "level": 4, "align_resolution": 4, "num_patches": 4}},
    eval_scenes=2,
    eval_align_resolution=8,
    eval_points=2,
    checkpoint_every=1,
    log_every=1,
)

FULL = Scale(
    name="full",
    encoder={"embed_dim": 192, "depth": 6, "num_heads": 3},
    intermediate_layers=2,
    widths=(128, 64, 64, 32, 32),
    depth=2,
    head_dim=32,
    kernel_size=7,
    vit_head_depth=5,
    steps=250,
    batch_size=8,
    seeds=3,
    image_side=128,
    num_tokens=64,
    train_scenes=256,
    decoder_lr=3e-4,
    backbone_lr=3e-4,
    schedule=None,
    loss_terms={"glob": {"kind": "glob", "align_resolution": 32},
                "loc4": {"kind": "loc", "level": 4, "align_resolution": 16, "num_patches": 16},
                "loc16": {"kind": "loc", "level": 16, "align_resolution": 8, "num_patches": 256}},
    eval_scenes=16,
    eval_align_resolution=32,
    eval_points=1,
    checkpoint_every=50,
    num_workers=1,
)

SCALES: dict[str, Scale] = {scale.name: scale for scale in (SMOKE, FULL)}
