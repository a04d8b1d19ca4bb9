"""The SurGe encoder: a DINOv2 ViT whose intermediate layers are 1x1-conv projected and summed.

``forward(image, token_rows, token_cols)``: the [0, 1] RGB image is resized (bilinear,
antialiased) to ``token_rows * 14`` x ``token_cols * 14``, ImageNet-normalised, run through the ViT;
each of the ``intermediate_layers`` (an int n = the last n blocks, or a list of block indices),
after the ViT's final LayerNorm, goes through its own 1x1 conv (``output_projections[i]``, to
``dim_out`` channels) and the results are summed (``reduction="sum"``, the released default).

Weights come only from local files: a SurGe checkpoint (``SurGe.from_pretrained``) or, for training,
DINOv2's released state dict through ``weights=``. Nothing is downloaded.
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import Literal, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .. import validation as check
from .layers import optional_width, per_stage
from .token_grid import token_grid  # noqa: F401 (re-exported: the encoder's grid rule)
from .vit import DinoVisionTransformer, remap_dinov2_state_dict, vit_config

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_DTYPES = {"bfloat16": torch.bfloat16, "bf16": torch.bfloat16, "float16": torch.float16, "fp16": torch.float16}


def load_state_dict_file(path: str | Path) -> dict[str, Tensor]:
    """A state dict from a local ``.safetensors`` or torch (``.pth``/``.pt``) file."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state = torch.load(path, map_location="cpu", weights_only=True)
    return state.get("model", state) if isinstance(state, dict) else state


def block_selection(layers, depth: int) -> int | list[int]:
    """``intermediate_layers``: the last n blocks (an int in [1, depth]) or increasing block indices."""

    def block_index(name: str, value) -> int:
        index = check.integer(name, value)
        if not 0 <= index < depth:
            raise check.InvalidValue(name, f"must be a block index of this {depth}-block ViT, in [0, {depth - 1}]", value)
        return index

    if isinstance(layers, (list, tuple)):
        indices = list(check.sequence("intermediate_layers", layers, block_index, min_length=1))
        if indices != sorted(set(indices)):
            raise check.InvalidValue("intermediate_layers", "must list distinct block indices in increasing order", layers)
        return indices
    count = check.integer("intermediate_layers", layers)
    if not 1 <= count <= depth:
        raise check.InvalidValue("intermediate_layers", f"must be a count of last blocks in [1, {depth}] or a list of block indices",
                                 layers)
    return count


class DINOv2Encoder(nn.Module):
    """Config keys as the released ``DINOv2Encoder``: ``backbone`` (``dinov2_vitl14``, ... or a dict of
    :class:`~surge.models.vit.ViTConfig` fields), ``intermediate_layers``, ``dim_out``, ``reduction``,
    ``pretrained``, ``frozen``. Added here: ``weights`` (local DINOv2 state dict for
    ``pretrained=True``) and ``autocast_dtype`` (``"bfloat16"``/``"float16"``: run the ViT and the
    projections under autocast on the input's device; None: the caller's precision).
    """

    def __init__(
        self,
        backbone: str | dict = "dinov2_vitl14",
        intermediate_layers: int | Sequence[int] = 4,
        dim_out: int | Sequence[int | None] | None = 1024,
        reduction: Literal["sum", "mean"] | None = "sum",
        pretrained: bool = False,
        weights: str | None = None,
        frozen: bool = False,
        autocast_dtype: str | None = None,
        image_mean: Sequence[float] = IMAGENET_MEAN,
        image_std: Sequence[float] = IMAGENET_STD,
    ):
        super().__init__()
        reduction = check.choice("reduction", reduction, ("sum", "mean", None))
        autocast_dtype = check.choice("autocast_dtype", autocast_dtype, (*_DTYPES, None))
        pretrained, frozen = check.boolean("pretrained", pretrained), check.boolean("frozen", frozen)
        weights = check.optional(check.string, "weights", weights)
        image_mean = check.sequence("image_mean", image_mean, check.real, length=3)
        image_std = check.sequence("image_std", image_std, check.positive, length=3)
        self.backbone = DinoVisionTransformer(vit_config(backbone))
        self.num_features = self.backbone.config.embed_dim
        self.intermediate_layers = intermediate_layers = block_selection(intermediate_layers, self.backbone.config.depth)
        count = intermediate_layers if isinstance(intermediate_layers, int) else len(intermediate_layers)
        dims = per_stage("dim_out", dim_out, count, optional_width, unit="intermediate layer")
        if reduction is not None and len(set(d or self.num_features for d in dims)) > 1:
            raise check.InvalidValue("dim_out", f"must give every layer one width to {reduction} them", dim_out)
        self.output_projections = nn.ModuleList(
            nn.Conv2d(self.num_features, d, kernel_size=1).to(memory_format=torch.channels_last) if d is not None else nn.Identity()
            for d in dims
        )
        self.reduction = reduction
        self.autocast_dtype = autocast_dtype
        self.register_buffer("image_mean", torch.tensor(image_mean).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(image_std).view(1, 3, 1, 1))
        if pretrained:
            if weights is None:
                raise ValueError(
                    "DINOv2Encoder(pretrained=True) needs weights='path/to/dinov2_vitl14_pretrain.pth' "
                    "(a local file: nothing is downloaded), or pretrained=False"
                )
            self.load_backbone_weights(weights)
        self.frozen = frozen
        if frozen:
            self.backbone.requires_grad_(False)
            self.backbone.eval()

    @property
    def output_widths(self) -> list[int]:
        """Channels of each feature ``forward`` returns: one (the reduced map) or one per layer (``reduction=None``)."""
        widths = [p.out_channels if isinstance(p, nn.Conv2d) else self.num_features for p in self.output_projections]
        return widths[:1] if self.reduction is not None else widths

    @property
    def patch_size(self) -> int:
        return self.backbone.patch_size

    def load_backbone_weights(self, path: str | Path) -> None:
        """Loads DINOv2's released weights (or dinov2-core's) from a local file, strictly."""
        state = remap_dinov2_state_dict(load_state_dict_file(path))
        expected = self.backbone.state_dict()
        problems = [f"missing key {k!r}" for k in expected if k not in state]
        problems += [f"unexpected key {k!r}" for k in state if k not in expected]
        problems += [f"key {k!r} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}"
                     for k, v in expected.items() if k in state and state[k].shape != v.shape]
        if problems:
            raise ValueError(f"{path}: not the weights of this DINOv2 ViT ({self.backbone.config.embed_dim} wide, "
                             f"{len(self.backbone.blocks)} blocks): {problems[0]} ({len(problems)} problems)")
        self.backbone.load_state_dict(state, strict=True)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.backbone.eval()
        return self

    def _precision(self, device: torch.device):
        if self.autocast_dtype is None:
            return nullcontext()
        return torch.autocast(device_type=device.type, dtype=_DTYPES[self.autocast_dtype])

    def resize_input(self, image: Tensor, token_rows: int, token_cols: int) -> Tensor:
        """The image at the ViT's input size, ``14 token_rows x 14 token_cols`` (bilinear, antialiased);
        unchanged when it is that size already (the resize would be the identity)."""
        size = (token_rows * self.patch_size, token_cols * self.patch_size)
        if tuple(image.shape[-2:]) == size:
            return image
        return F.interpolate(image, size, mode="bilinear", align_corners=False, antialias=True)

    def forward(self, image: Tensor, token_rows: int, token_cols: int, return_class_token: bool = False):
        """image [B, 3, H, W] in [0, 1] -> features [B, dim_out, token_rows, token_cols] (channels-last
        memory), or a list of them for ``reduction=None``; plus the last class token [B, C] if asked."""
        image = self.resize_input(image, token_rows, token_cols)
        image = (image - self.image_mean) / self.image_std
        with self._precision(image.device), (torch.no_grad() if self.frozen else nullcontext()):
            layers = self.backbone.get_intermediate_layers(image, self.intermediate_layers)
        with self._precision(image.device):
            features = [proj(feat) for proj, (feat, _) in zip(self.output_projections, layers, strict=True)]
        if self.reduction == "sum":
            features = torch.stack(features).sum(dim=0)
        elif self.reduction == "mean":
            features = torch.stack(features).mean(dim=0)
        if return_class_token:
            return features, layers[-1][1]
        return features
