"""Learning rates and parameter groups of the paper's recipe (appendix C, Figure D).

Decoder (every parameter outside the DINOv2 backbone, the encoder's output projections included),
as a multiple of its peak rate:

* linear warmup over ``warmup_steps`` (step s gets ``(s + 1) / warmup_steps``);
* then the reciprocal square root decay of Zhai et al., ``1 / sqrt(1 + (s - warmup) / timescale)``;
* the last ``cooldown_fraction`` of the steps multiply that by ``1 - sqrt(p)`` and add ``lr_min``
  (``lr_min_factor`` of the peak), ``p`` in (0, 1] the cooldown progress, so the rate ends at lr_min.

Backbone: frozen (no gradient, rate 0) for ``backbone_frozen_steps``; then warmed up linearly over
``backbone_warmup_steps`` towards 0.1 x the decoder's multiplier at the end of that warmup (the
paper's "0.1 times the decoder schedule evaluated at step 2000" with 0.1 = backbone / decoder peak);
after that it follows the decoder's multiplier (phase-aligned) at the backbone's own peak.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from surge import validation as check

from .config import OptimConfig, ScheduleConfig

__all__ = ["LRSchedule", "parameter_groups", "is_backbone_parameter"]


def is_backbone_parameter(name: str) -> bool:
    return name.startswith("encoder.backbone.") or ".encoder.backbone." in name


class LRSchedule:
    """Multipliers of the two groups' peak rates at a step (a pure function: resuming is exact)."""

    def __init__(self, schedule: ScheduleConfig, total_steps: int):
        schedule.validate()
        check.integer_at_least("total_steps", total_steps, 1)
        self.s = schedule
        self.total_steps = total_steps
        self.cooldown_start = total_steps - int(round(schedule.cooldown_fraction * total_steps))

    def decoder(self, step: int) -> float:
        s = self.s
        if step < s.warmup_steps:
            return (step + 1) / s.warmup_steps
        value = self._rsqrt(step)
        if step >= self.cooldown_start and self.cooldown_start < self.total_steps:
            progress = (step - self.cooldown_start + 1) / (self.total_steps - self.cooldown_start)
            value = self._rsqrt(self.cooldown_start) * (1 - math.sqrt(min(progress, 1.0))) + s.lr_min_factor
        return value

    def _rsqrt(self, step: int) -> float:
        return 1 / math.sqrt(1 + max(step - self.s.warmup_steps, 0) / self.s.timescale)

    def backbone_frozen(self, step: int) -> bool:
        return step < self.s.backbone_frozen_steps

    def backbone(self, step: int) -> float:
        s = self.s
        if self.backbone_frozen(step):
            return 0.0
        warm = step - s.backbone_frozen_steps
        if warm < s.backbone_warmup_steps:
            end = s.backbone_frozen_steps + s.backbone_warmup_steps
            return (warm + 1) / s.backbone_warmup_steps * self.decoder(end)
        return self.decoder(step)

    def apply(self, optimizer: torch.optim.Optimizer, step: int) -> dict[str, float]:
        """Sets each group's ``lr`` for ``step``; returns them by group name."""
        rates = {}
        for group in optimizer.param_groups:
            factor = self.backbone(step) if group["name"] == "backbone" else self.decoder(step)
            group["lr"] = group["peak_lr"] * factor
            rates[group["name"]] = group["lr"]
        return rates


def parameter_groups(model: nn.Module, optim: OptimConfig) -> list[dict]:
    """AdamW groups: ``decoder`` (peak ``decoder_lr``) and ``backbone`` (peak ``backbone_lr``), both > 0:
    the schedule sets each step's rate after AdamW's own check of its rates has run."""
    optim.validate()
    backbone, decoder = [], []
    for name, parameter in model.named_parameters():
        (backbone if is_backbone_parameter(name) else decoder).append(parameter)
    groups = [{"name": "decoder", "params": decoder, "peak_lr": optim.decoder_lr, "lr": 0.0}]
    if backbone:
        groups.append({"name": "backbone", "params": backbone, "peak_lr": optim.backbone_lr, "lr": 0.0})
    return groups
