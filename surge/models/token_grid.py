"""The token grid and the smallest grid a decoder runs on: shared by the encoder, the decoders' base
class and the inference checks, and importing none of them (so none of them import each other)."""

from __future__ import annotations

import math

from torch import nn


def token_grid(num_tokens: int, aspect_ratio: float) -> tuple[int, int]:
    """(rows, cols) of the token grid for a budget of ``num_tokens`` and width / height ``aspect_ratio``."""
    return int((num_tokens / aspect_ratio) ** 0.5), int((num_tokens * aspect_ratio) ** 0.5)


def decoder_levels(decoder: nn.Module) -> list[nn.Module]:
    """The decoder's modules per resolution level (``PointDecoder.level_modules``), or the decoder as one."""
    levels = getattr(decoder, "level_modules", None)
    return list(levels()) if callable(levels) else [decoder]


def minimum_token_grid(decoder: nn.Module) -> tuple[int, int]:
    """The smallest (rows, cols) the decoder runs on: level l works on the grid times 2^l, and each
    neighborhood attention there needs ``kernel_size * dilation`` tokens per axis (a reflect-padded
    convolution needs more than its padding)."""
    need = [1, 1]
    for level, stage in enumerate(decoder_levels(decoder)):
        for module in stage.modules():
            if hasattr(module, "kernel_size") and hasattr(module, "dilation") and not isinstance(module, nn.modules.conv._ConvNd):
                extents = [k * d for k, d in zip(module.kernel_size, module.dilation)]
            elif isinstance(module, nn.Conv2d) and module.padding_mode == "reflect":
                extents = [p + 1 for p in module.padding]
            else:
                continue
            for axis in (0, 1):
                need[axis] = max(need[axis], math.ceil(extents[axis] / 2**level))
    return need[0], need[1]
