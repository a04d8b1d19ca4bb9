"""ConvStack: MoGe-2's convolutional point decoder (the paper's "ConvStack" row), at any width.

MoGe-2 decodes points with two conv stacks in series over the same five resolution levels (the
token grid times 1, 2, 4, 8, 16): a *neck*, whose per-level maps feed a *points head*. At level l a
stack adds a 1x1 projection of its input to its running map, runs ``depth[l]`` residual conv blocks
(ReLU, 3x3 conv, ReLU, 3x3 conv, plus skip; no norms, replicate padding), emits a 1x1 projection
(or, without one, the map itself) and resamples 2x into the next level's width: ConvTranspose2d 2x2
(taps initialised equal) + 3x3 conv for the first three steps, bilinear + 3x3 conv for the last.

MoGe-2's released configuration: widths (1024, 256, 128, 64, 32), neck blocks (0, 2, 2, 2, 0), head
blocks (0, 1, 1, 1, 0). Against ConvStack-L's (1024, 512, 256, 128, 64) with 3 blocks at every level,
that is half the width from level 2 on and 9 residual blocks instead of 15. The neck takes SurGe's inputs
(encoder features + UV at level 1, UV alone after), as NAD and ConvStack-L do.
"""

from __future__ import annotations

from typing import Sequence

from torch import Tensor, nn

from .convstack import ResidualConvBlock
from .. import validation as check
from . import weight_casts
from .layers import UPSAMPLE_MODES, PointDecoder, UpsampleBlock, linear_width, optional_width, per_stage, run_block

MOGE2_WIDTHS = (1024, 256, 128, 64, 32)
MOGE2_NECK_DEPTH = (0, 2, 2, 2, 0)
MOGE2_HEAD_DEPTH = (0, 1, 1, 1, 0)
MOGE2_UPSAMPLE = ("conv_transpose", "conv_transpose", "conv_transpose", "bilinear")


class ConvStackPass(nn.Module):
    """One stack over the levels: channels-last ``[B, X_l, Y_l, dim_in[l]]`` (or None) in, per level
    the running map after its blocks (through ``output_projections[l]`` where ``dim_out[l]`` is set) out."""

    def __init__(self, dim_in: Sequence[int | None], dim_out: Sequence[int | None], widths: Sequence[int],
                 depth: Sequence[int], upsample_mode: Sequence[str], padding_mode: str):
        super().__init__()
        n = len(widths)
        self.input_projections = nn.ModuleList(
            weight_casts.Linear(d, w) if d is not None else nn.Identity() for d, w in zip(dim_in, widths))
        self.blocks = nn.ModuleList(
            nn.Sequential(*(ResidualConvBlock(w, 3, padding_mode) for _ in range(blocks))) for w, blocks in zip(widths, depth))
        self.output_projections = nn.ModuleList(
            weight_casts.Linear(w, d) if d is not None else nn.Identity() for d, w in zip(dim_out, widths))
        self.resamplers = nn.ModuleList(
            UpsampleBlock(widths[i], widths[i + 1], mode=upsample_mode[i], refine_kernel_size=3, refine_padding_mode=padding_mode)
            for i in range(n - 1))
        self.grad_checkpointing = False

    def forward(self, features: Sequence[Tensor | None]) -> list[Tensor]:
        outputs, x = [], None
        for level, feature in enumerate(features):
            if feature is not None:
                feature = self.input_projections[level](feature)
                x = feature if x is None else x + feature
                del feature
            if x is None:
                raise ValueError("the first ConvStack level needs an input feature")
            # Channels-last [B, X, Y, C] is a channels-last-memory NCHW tensor after this free permute.
            x = x.permute(0, 3, 1, 2)
            for block in self.blocks[level]:
                x = run_block(block, x, checkpointed=self.grad_checkpointing)
            x = x.permute(0, 2, 3, 1)
            outputs.append(self.output_projections[level](x))
            if level < len(self.resamplers):
                x = self.resamplers[level](x)
        return outputs


class ConvStack(PointDecoder):
    """MoGe-2's neck + points head. ``dim_in`` / ``dim_out`` as :class:`~surge.models.nad.NAD`'s;
    ``depth`` the neck's blocks per level, ``head_depth`` the points head's; per-level arguments take a
    value or a list."""

    def __init__(
        self,
        dim_in: Sequence[int | None],
        dim_out: Sequence[int | None],
        embed_dim: Sequence[int] = MOGE2_WIDTHS,
        depth: int | Sequence[int] = MOGE2_NECK_DEPTH,
        head_depth: int | Sequence[int] = MOGE2_HEAD_DEPTH,
        upsample_mode: str | Sequence[str] = MOGE2_UPSAMPLE,
        padding_mode: str = "replicate",
    ):
        super().__init__()
        n = len(embed_dim)
        dim_in, dim_out = per_stage("dim_in", dim_in, n, optional_width), per_stage("dim_out", dim_out, n, optional_width)
        depth = per_stage("depth", depth, n, check.at_least(0))
        head_depth = per_stage("head_depth", head_depth, n, check.at_least(0))
        modes = per_stage("upsample_mode", upsample_mode, n - 1, lambda name, v: check.choice(name, v, UPSAMPLE_MODES),
                          unit="stage boundary")
        self.dim_out = dim_out
        self.neck = ConvStackPass(dim_in, [None] * n, embed_dim, depth, modes, padding_mode)
        self.head = ConvStackPass(list(embed_dim), dim_out, embed_dim, head_depth, modes, padding_mode)

    @property
    def num_stages(self) -> int:
        return len(self.dim_out)

    def level_modules(self) -> list[nn.Module]:
        """Level l: both passes' input projection, blocks and output projection there, and the resamplers into it."""
        passes = (self.neck, self.head)
        return [nn.ModuleList([module for stack in passes for module in (
                    stack.input_projections[level], stack.blocks[level], stack.output_projections[level],
                    *([stack.resamplers[level - 1]] if level else []))])
                for level in range(self.num_stages)]

    @property
    def input_widths(self) -> list[int | None]:
        return [linear_width(layer, "in") for layer in self.neck.input_projections]

    @property
    def output_width(self) -> int | None:
        return linear_width(self.head.output_projections[-1], "out")

    def set_grad_checkpointing(self, enable: bool = True) -> "ConvStack":
        self.neck.grad_checkpointing = self.head.grad_checkpointing = bool(enable)
        return self

    def forward_channels_last(self, features: Sequence[Tensor | None]) -> list[Tensor | None]:
        """features[l]: [B, X_l, Y_l, dim_in[l]] or None -> outputs[l]: [B, X_l, Y_l, dim_out[l]] or None."""
        self._check_features(features)
        outputs = self.head(self.neck(features))
        return [output if d is not None else None for output, d in zip(outputs, self.dim_out)]
