"""Axial 2-D rotary position embedding, numerically identical to timm's
``RotaryEmbeddingCat(dim=D, temperature=T, in_pixels=False)`` + ``apply_rot_embed_cat(half=False)``.

D/4 frequency bands w_m = T^(-m / (D/4)). Channel pair (2p, 2p+1) rotates by ``row * w_p`` for
p < D/4 and by ``col * w_(p - D/4)`` otherwise; positions are integer token indices ('ij' grid).
"""

from __future__ import annotations

import math

import torch


def rope_temperature(kernel_size: int, dilation: int = 1) -> float:
    """The released NAD's temperature: the effective window extent over pi, at least 1."""
    return max(1.0, (dilation * (kernel_size - 1) + 1) / math.pi)


def neighborhood_temperature(kernel_size, dilation) -> float:
    """The temperature of a per-axis neighbourhood: the larger axis's (both axes share one table)."""
    return max(rope_temperature(k, d) for k, d in zip(kernel_size, dilation))


def band_frequencies(head_dim: int, temperature: float, device=None) -> torch.Tensor:
    """The D/4 fp32 frequencies w_m = T^(-m / (D/4)), computed as timm does (every backend uses these)."""
    bands = head_dim // 4
    return 1.0 / (temperature ** (torch.arange(bands, device=device, dtype=torch.float32) / bands))


def rope_tables(X: int, Y: int, head_dim: int, temperature: float, device=None):
    """(sin, cos), each [X, Y, head_dim] in fp32, one angle per channel pair repeated twice."""
    if head_dim % 4:
        raise ValueError(f"head_dim must be divisible by 4 for 2-D RoPE, got {head_dim}")
    bands = head_dim // 4
    freqs = band_frequencies(head_dim, temperature, device)
    rows = torch.arange(X, device=device, dtype=torch.float32)[:, None, None] * freqs  # [X, 1, M]
    cols = torch.arange(Y, device=device, dtype=torch.float32)[None, :, None] * freqs  # [1, Y, M]
    angles = torch.cat([rows.expand(X, Y, bands), cols.expand(X, Y, bands)], dim=-1)
    angles = angles.repeat_interleave(2, dim=-1)
    return angles.sin(), angles.cos()


def apply_rope(x: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
    """Rotates x [B, X, Y, heads, D] by the tables [X, Y, D]: (x0, x1) -> (x0 c - x1 s, x1 c + x0 s)."""
    x0, x1 = x[..., 0::2], x[..., 1::2]
    rotated_half = torch.stack([-x1, x0], dim=-1).reshape(x.shape)
    return (x * cos[:, :, None] + rotated_half * sin[:, :, None]).to(x.dtype)
