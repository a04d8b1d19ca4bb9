"""DINOv2's ViT (patch 14), written small: module and parameter names are DINOv2's, so its released
``*_pretrain.pth`` state dicts (and those of the trimmed ``dinov2-core`` package) load with
``strict=True`` after :func:`remap_dinov2_state_dict`.

Inference behaviour matches DINOv2's hub models: learned absolute position embeddings for a 37 x 37
grid (518 px), bicubically resized with DINOv2's +0.1 offset for other grids, a final LayerNorm
applied to every returned intermediate layer, LayerScale (gamma) in every block.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .. import validation as check
from .layers import LayerScale, run_block


@dataclass(frozen=True)
class ViTConfig:
    embed_dim: int
    depth: int
    num_heads: int
    patch_size: int = 14
    img_size: int = 518
    mlp_ratio: float = 4.0
    ffn: str = "mlp"  # "mlp" (GELU) or "swiglu" (ViT-g)
    num_register_tokens: int = 0
    interpolate_antialias: bool = False
    interpolate_offset: float = 0.1
    init_values: float = 1.0

    def __post_init__(self):
        for name in ("embed_dim", "depth", "num_heads", "patch_size"):
            check.integer_at_least(name, getattr(self, name), 1)
        if self.embed_dim % self.num_heads:
            raise check.InvalidValue("num_heads", f"must divide embed_dim = {self.embed_dim}", self.num_heads)
        check.integer_at_least("img_size", self.img_size, self.patch_size)
        check.positive("mlp_ratio", self.mlp_ratio)
        check.choice("ffn", self.ffn, ("mlp", "swiglu"))
        check.integer_at_least("num_register_tokens", self.num_register_tokens, 0)
        check.boolean("interpolate_antialias", self.interpolate_antialias)
        check.real("interpolate_offset", self.interpolate_offset)
        check.real("init_values", self.init_values)


_SIZES = {
    "vits14": dict(embed_dim=384, depth=12, num_heads=6),
    "vitb14": dict(embed_dim=768, depth=12, num_heads=12),
    "vitl14": dict(embed_dim=1024, depth=24, num_heads=16),
    "vitg14": dict(embed_dim=1536, depth=40, num_heads=24, ffn="swiglu"),
}
_REGISTERS = dict(num_register_tokens=4, interpolate_antialias=True, interpolate_offset=0.0)

VIT_CONFIGS: dict[str, ViTConfig] = {
    **{f"dinov2_{size}": ViTConfig(**args) for size, args in _SIZES.items()},
    **{f"dinov2_{size}_reg": ViTConfig(**args, **_REGISTERS) for size, args in _SIZES.items()},
}


def vit_config(backbone: str | dict) -> ViTConfig:
    """A named DINOv2 model (``dinov2_vitl14``, ``dinov2_vits14_reg``, ...) or a dict of ViTConfig fields."""
    if isinstance(backbone, dict):
        check.keywords("backbone", backbone, ViTConfig)
        try:
            return ViTConfig(**backbone)
        except check.InvalidArgument as error:
            raise error.within("backbone") from None
    if not isinstance(backbone, str):
        raise check.InvalidType("backbone", "must be a DINOv2 name or a mapping of ViTConfig fields", backbone)
    return VIT_CONFIGS[check.choice("backbone", backbone, sorted(VIT_CONFIGS))]


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3):
        super().__init__()
        self.patch_size = (patch_size, patch_size)
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class SwiGLUFFN(nn.Module):
    """ViT-g's FFN; DINOv2 shrinks the hidden width to 2/3, rounded up to a multiple of 8."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        hidden = (int(hidden * 2 / 3) + 7) // 8 * 8
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        gate, value = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(gate) * value)


class Block(nn.Module):
    def __init__(self, config: ViTConfig):
        super().__init__()
        dim, hidden = config.embed_dim, int(config.embed_dim * config.mlp_ratio)
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, config.num_heads)
        self.ls1 = LayerScale(dim, config.init_values)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = SwiGLUFFN(dim, hidden) if config.ffn == "swiglu" else Mlp(dim, hidden)
        self.ls2 = LayerScale(dim, config.init_values)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    def __init__(self, config: ViTConfig):
        super().__init__()
        self.config = config
        dim = config.embed_dim
        self.patch_size = config.patch_size
        self.num_register_tokens = config.num_register_tokens
        self.patch_embed = PatchEmbed(config.patch_size, dim)
        grid = config.img_size // config.patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        self.register_tokens = (
            nn.Parameter(torch.zeros(1, config.num_register_tokens, dim)) if config.num_register_tokens else None
        )
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.grad_checkpointing = False  # set_grad_checkpointing: blocks recomputed in the backward
        self._init_weights()

    def set_grad_checkpointing(self, enable: bool = True) -> "DinoVisionTransformer":
        self.grad_checkpointing = bool(enable)
        return self

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)

    def interpolate_pos_encoding(self, tokens: Tensor, height: int, width: int) -> Tensor:
        """Position embeddings for an image of height x width pixels (DINOv2's resizing rule)."""
        patches = tokens.shape[1] - 1
        stored = self.pos_embed.shape[1] - 1
        if patches == stored and height == width:
            return self.pos_embed
        pos_embed = self.pos_embed.float()
        side = int(math.sqrt(stored))
        rows, cols = height // self.patch_size, width // self.patch_size
        grid = pos_embed[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
        offset = self.config.interpolate_offset
        resize = (
            dict(scale_factor=((rows + offset) / side, (cols + offset) / side)) if offset else dict(size=(rows, cols))
        )
        grid = F.interpolate(grid, mode="bicubic", antialias=self.config.interpolate_antialias, **resize)
        grid = grid.permute(0, 2, 3, 1).reshape(1, -1, pos_embed.shape[-1])
        return torch.cat([pos_embed[:, :1], grid], dim=1).to(tokens.dtype)

    def prepare_tokens(self, image: Tensor) -> Tensor:
        b, _, height, width = image.shape
        x = self.patch_embed(image)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)
        x = x + self.interpolate_pos_encoding(x, height, width)
        if self.register_tokens is not None:
            x = torch.cat([x[:, :1], self.register_tokens.expand(b, -1, -1), x[:, 1:]], dim=1)
        return x

    def get_intermediate_layers(
        self, image: Tensor, n: int | Sequence[int] = 1
    ) -> list[tuple[Tensor, Tensor]]:
        """(patch features [B, C, rows, cols], class token [B, C]) of the last ``n`` blocks (int) or
        of the listed block indices, each passed through the final norm."""
        take = set(range(len(self.blocks) - n, len(self.blocks))) if isinstance(n, int) else set(n)
        if not take or not take <= set(range(len(self.blocks))):
            raise ValueError(f"intermediate layers {n!r} are not blocks of this {len(self.blocks)}-block ViT")
        b, _, height, width = image.shape
        rows, cols = height // self.patch_size, width // self.patch_size
        x = self.prepare_tokens(image)
        outputs = []
        for index, block in enumerate(self.blocks):
            x = run_block(block, x, checkpointed=self.grad_checkpointing)
            if index in take:
                normed = self.norm(x)
                patches = normed[:, 1 + self.num_register_tokens:]
                outputs.append((patches.reshape(b, rows, cols, -1).permute(0, 3, 1, 2), normed[:, 0]))
        return outputs


_CHUNKED_BLOCK = re.compile(r"^blocks\.\d+\.(\d+)\.")
_PREFIXES = ("module.", "backbone.", "encoder.backbone.")


def remap_dinov2_state_dict(state_dict: dict[str, Tensor]) -> dict[str, Tensor]:
    """DINOv2 checkpoint keys -> this module's keys.

    Handles DINOv2's released hub weights (drops the training-only ``mask_token``), its
    block-chunked training checkpoints (``blocks.<chunk>.<index>.`` -> ``blocks.<index>.``), the
    trimmed dinov2-core package (same names, no mask token) and wrapper prefixes
    (``module.``, ``backbone.``, ``encoder.backbone.``).
    """
    remapped = {}
    for key, value in state_dict.items():
        for prefix in _PREFIXES:
            if key.startswith(prefix):
                key = key[len(prefix):]
                break
        if key == "mask_token":
            continue
        remapped[_CHUNKED_BLOCK.sub(r"blocks.\1.", key)] = value
    return remapped
