"""ViTHead: a plain transformer decoder with a pixel-shuffle output (the paper's "ViT" row, after pi^3's).

All processing happens at the token grid: a Linear projection of SurGe's encoder output (with UV),
``depth`` pre-norm transformer blocks with global self-attention (DINOv2's block: LayerNorm, attention,
LayerScale, LayerNorm, GELU MLP, LayerScale), a final LayerNorm, and a Linear to
``dim_out * 16 * 16`` values per token that a pixel shuffle spreads over the token's 16 x 16 output
pixels. No stage sees a finer resolution than the tokens: the paper's explanation of this head's
patch-aligned artifacts. pi^3's point decoder is 5 blocks of width 1024 with 16 heads (the defaults).
"""

from __future__ import annotations

from typing import Sequence

from torch import Tensor, nn

from .. import validation as check
from .layers import SingleLevelDecoder, run_block
from .vit import Block, ViTConfig

OUTPUT_SCALE = 16  # pixels per token side: the decoder output is 16x the token grid


class ViTHead(SingleLevelDecoder):
    """One input: ``[B, rows, cols, dim_in]``; output ``[B, 16 rows, 16 cols, dim_out]``."""

    def __init__(self, dim_in: int, dim_out: int = 3, embed_dim: int = 1024, depth: int = 5, num_heads: int = 16,
                 mlp_ratio: float = 4.0):
        super().__init__()
        depth = check.integer_at_least("depth", depth, 0)  # 0: the pixel shuffle alone
        # the settings of one block (ViTConfig checks widths, heads and ratio; its depth is the blocks')
        config = ViTConfig(embed_dim=embed_dim, depth=1, num_heads=num_heads, mlp_ratio=mlp_ratio)
        self.dim_out = check.integer_at_least("dim_out", dim_out, 1)
        self.input_projection = nn.Linear(check.integer_at_least("dim_in", dim_in, 1), embed_dim)
        self.blocks = nn.ModuleList(Block(config) for _ in range(depth))
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.output_projection = nn.Linear(embed_dim, dim_out * OUTPUT_SCALE**2)

    @property
    def input_widths(self) -> list[int]:
        return [self.input_projection.in_features]

    @property
    def output_width(self) -> int:
        return self.dim_out

    def forward_channels_last(self, features: Sequence[Tensor | None]) -> list[Tensor]:
        self._check_features(features)
        (x,) = features
        batch, rows, cols, _ = x.shape
        x = self.input_projection(x).reshape(batch, rows * cols, -1)
        for block in self.blocks:
            x = run_block(block, x, checkpointed=self.grad_checkpointing)
        x = self.output_projection(self.norm(x))
        s = OUTPUT_SCALE
        x = x.reshape(batch, rows, cols, s, s, self.dim_out).permute(0, 1, 3, 2, 4, 5)
        return [x.reshape(batch, rows * s, cols * s, self.dim_out)]
