"""ConvStack-L, the paper's convolutional baseline decoder.

Same stages, widths, depth, inputs, UV handling and upsampling as :class:`~surge.models.nad.NAD`
(so the two are drop-in replacements with identical input and output shapes), with every NAD block
replaced by a residual conv block ``x + conv2(relu(conv1(relu(x))))`` (3x3 convs, no norm).
Input and output projections are Linears on the channels-last map (1x1 convs in effect).
"""

from __future__ import annotations

from typing import Sequence

from torch import Tensor, nn

from .. import validation as check
from . import weight_casts
from .layers import StagedDecoder, UpsampleBlock, check_decoder_widths, check_upsampling, odd_kernel, per_stage, run_block


class ResidualConvBlock(nn.Module):
    """[B, C, H, W] -> same; runs on channels-last memory."""

    def __init__(self, channels: int, kernel_size: int = 3, padding_mode: str = "zeros"):
        super().__init__()
        self.act1 = nn.ReLU()
        self.conv1 = weight_casts.Conv2d(channels, channels, kernel_size, padding=kernel_size // 2, padding_mode=padding_mode)
        self.act2 = nn.ReLU(inplace=True)  # on conv1's output, which nothing else reads (act1's input is the residual)
        self.conv2 = weight_casts.Conv2d(channels, channels, kernel_size, padding=kernel_size // 2, padding_mode=padding_mode)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(self.act2(self.conv1(self.act1(x))))


class ConvStackStage(nn.Module):
    def __init__(self, dim_in: int | None, dim_out: int | None, embed_dim: int, next_embed_dim: int | None, depth: int,
                 kernel_size: int, upsample_mode: str | None, upsample_refine_kernel_size: int | None):
        super().__init__()
        self.input_projection = weight_casts.Linear(dim_in, embed_dim) if dim_in is not None else nn.Identity()
        self.blocks = nn.Sequential(*(ResidualConvBlock(embed_dim, kernel_size) for _ in range(depth)))
        self.output_projection = weight_casts.Linear(embed_dim, dim_out) if dim_out is not None else None
        self.grad_checkpointing = False
        self.upsample = (
            UpsampleBlock(embed_dim, next_embed_dim, mode=upsample_mode, refine_kernel_size=upsample_refine_kernel_size)
            if upsample_mode is not None and next_embed_dim is not None
            else None
        )

    def forward(self, feature: Tensor | None, x: Tensor | None) -> tuple[Tensor | None, Tensor]:
        if feature is not None:
            feature = self.input_projection(feature)
            x = feature if x is None else x + feature
            del feature  # not held while the blocks run: one activation less at the eager peak
        if x is None:
            raise ValueError("the first ConvStack stage needs an input feature")
        # A channels-last [B, X, Y, C] tensor is a channels-last-memory NCHW tensor after this free permute.
        x = x.permute(0, 3, 1, 2)
        for block in self.blocks:
            x = run_block(block, x, checkpointed=self.grad_checkpointing)
        x = x.permute(0, 2, 3, 1)
        output = self.output_projection(x) if self.output_projection is not None else None
        if self.upsample is not None:
            x = self.upsample(x)
        return output, x


class ConvStackL(StagedDecoder):
    """Arguments as :class:`~surge.models.nad.NAD` (the attention-only ones do not apply)."""

    def __init__(
        self,
        dim_in: Sequence[int | None],
        dim_out: Sequence[int | None],
        embed_dim: Sequence[int] = (1024, 512, 256, 128, 64),
        depth: int | Sequence[int] = 3,
        kernel_size: int = 3,
        upsample_mode: str | Sequence[str] = "conv_transpose",
        upsample_refine_kernel_size: int | None | Sequence = 3,
    ):
        super().__init__()
        dim_in, dim_out, embed_dim = check_decoder_widths(dim_in, dim_out, embed_dim)
        n = len(embed_dim)
        depth = per_stage("depth", depth, n, check.at_least(0))
        kernel_size = odd_kernel("kernel_size", kernel_size)
        upsampling = check_upsampling(n, upsample_mode, upsample_refine_kernel_size)
        modes, refine = upsampling["upsample_mode"], upsampling["upsample_refine_kernel_size"]
        self.stages = nn.ModuleList(
            ConvStackStage(dim_in[i], dim_out[i], embed_dim[i], embed_dim[i + 1] if i + 1 < n else None, depth[i],
                           kernel_size, modes[i], refine[i])
            for i in range(n)
        )
