"""DPTHead: a DPT-style decoder (the paper's "DPT head" row, after VGGT's), on SurGe's encoder output.

DPT reassembles ViT features into a four-level pyramid (4x, 2x, 1x and 1/2 the token grid) and fuses
it coarse to fine with RefineNet blocks. Here the four levels are reassembled from the one map every
SurGe decoder gets (the summed projections of the encoder's intermediate layers, with UV), so that the
decoder ablation changes the decoder alone; VGGT's head reads four separate backbone layers instead.

* reassemble, level i: a 1x1 projection to ``out_channels[i]``, resized by ConvTranspose2d 4x4 / 2x2
  (stride = size), identity, or a stride-2 3x3 conv; then a 3x3 conv (no bias) to ``features``;
* fusion, coarse to fine: ``x + unit(skip)`` (not at the coarsest level), ``unit``, bilinear
  resize to the next level (align_corners=True; 2x after the finest), 1x1 conv; ``unit`` is a
  residual conv block (ReLU, 3x3, ReLU, 3x3, plus skip; no norm);
* output: 3x3 conv to ``features / 2``, bilinear resize to 16x the token grid, 3x3 conv to
  ``head_hidden``, ReLU, 1x1 conv to the 3 point channels.

VGGT's widths for a ViT-L are ``features=256``, ``out_channels=(256, 512, 1024, 1024)``: the defaults.
"""

from __future__ import annotations

from typing import Sequence

import torch.nn.functional as F
from torch import Tensor, nn

from . import weight_casts
from .convstack import ResidualConvBlock
from .layers import SingleLevelDecoder, run_block

OUTPUT_SCALE = 16  # the decoder output is 16x the token grid, as every SurGe decoder's


def _resize_layer(channels: int, level: int) -> nn.Module:
    if level == 0:
        return weight_casts.ConvTranspose2d(channels, channels, kernel_size=4, stride=4)
    if level == 1:
        return weight_casts.ConvTranspose2d(channels, channels, kernel_size=2, stride=2)
    if level == 2:
        return nn.Identity()
    return weight_casts.Conv2d(channels, channels, kernel_size=3, stride=2, padding=1)


class FusionBlock(nn.Module):
    """RefineNet fusion on NCHW maps: ``x (+ unit(skip))``, ``unit``, resize, 1x1 conv."""

    def __init__(self, features: int, with_skip: bool):
        super().__init__()
        self.skip_unit = ResidualConvBlock(features) if with_skip else None
        self.unit = ResidualConvBlock(features)
        self.out_conv = weight_casts.Conv2d(features, features, kernel_size=1)

    def forward(self, x: Tensor, skip: Tensor | None, size: tuple[int, int]) -> Tensor:
        if skip is not None:
            x = x + self.skip_unit(skip)
        x = F.interpolate(self.unit(x), size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class DPTHead(SingleLevelDecoder):
    """One input: ``[B, rows, cols, dim_in]`` (encoder features + UV at the token grid); output the
    ``dim_out``-channel map at 16x the grid."""

    def __init__(self, dim_in: int, dim_out: int = 3, features: int = 256,
                 out_channels: Sequence[int] = (256, 512, 1024, 1024), head_hidden: int = 32):
        super().__init__()
        if len(out_channels) != 4:
            raise ValueError(f"out_channels needs one width per pyramid level (4), got {list(out_channels)}")
        if features < 2:
            raise ValueError(f"features must be >= 2, got {features}")
        self.projects = nn.ModuleList(weight_casts.Linear(dim_in, c) for c in out_channels)
        self.resize_layers = nn.ModuleList(_resize_layer(c, i) for i, c in enumerate(out_channels))
        self.layers_rn = nn.ModuleList(weight_casts.Conv2d(c, features, kernel_size=3, padding=1, bias=False) for c in out_channels)
        # fusions[i] ends at pyramid level i; the coarsest (3) has no skip input.
        self.fusions = nn.ModuleList(FusionBlock(features, with_skip=i < 3) for i in range(4))
        self.output_conv1 = weight_casts.Conv2d(features, features // 2, kernel_size=3, padding=1)
        self.output_conv2 = nn.Sequential(
            weight_casts.Conv2d(features // 2, head_hidden, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            weight_casts.Conv2d(head_hidden, dim_out, kernel_size=1),
        )

    @property
    def input_widths(self) -> list[int]:
        return [self.projects[0].in_features]

    @property
    def output_width(self) -> int:
        return self.output_conv2[-1].out_channels

    def forward_channels_last(self, features: Sequence[Tensor | None]) -> list[Tensor]:
        self._check_features(features)
        (x,) = features
        _, rows, cols, _ = x.shape
        pyramid = [rn(resize(project(x).permute(0, 3, 1, 2)))
                   for project, resize, rn in zip(self.projects, self.resize_layers, self.layers_rn)]
        path = None
        for level in (3, 2, 1, 0):
            inputs = (pyramid[3], None) if level == 3 else (path, pyramid[level])
            finer = pyramid[level - 1].shape[-2:] if level > 0 else tuple(2 * s for s in pyramid[0].shape[-2:])
            path = run_block(self.fusions[level], *inputs, tuple(finer), checkpointed=self.grad_checkpointing)
        out = F.interpolate(self.output_conv1(path), size=(OUTPUT_SCALE * rows, OUTPUT_SCALE * cols),
                            mode="bilinear", align_corners=True)
        return [self.output_conv2(out).permute(0, 2, 3, 1)]
