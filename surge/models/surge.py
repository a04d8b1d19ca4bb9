"""SurGe: DINOv2 encoder + NAD decoder -> affine-invariant point map; ``infer`` -> camera-space geometry.

Forward (as the released model): token grid ``rows = int(sqrt(n / ar))``, ``cols = int(sqrt(n * ar))``
for a budget of n tokens and aspect ratio ``ar = W / H``; encoder features [B, 1024, rows, cols]; at
every decoder stage l (grid ``rows * 2^l`` x ``cols * 2^l``) the view-plane UV of the *image's* aspect
ratio is appended (``concat_uv``); the decoder runs in fp32 whatever the caller's autocast; its last
output [B, 16 rows, 16 cols, 3] is resized bilinearly to H x W, then remapped
``(xi, eta, rho) -> (xi e^rho, eta e^rho, e^rho)`` (``remap_output="exp"``).

Checkpoints are a folder with ``config.json`` (the constructor arguments, released format) and
``model.safetensors`` (the state dict); see docs/model.md.
"""

from __future__ import annotations

import copy
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Literal, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry.camera import (
    depth_to_points,
    focal_to_intrinsics,
    fov_x_to_focal,
    normalized_view_plane_uv,
    recover_focal_shift,
)
from .convstack import ConvStackL
from .dpt import DPTHead
from .encoder import DINOv2Encoder, token_grid
from .moge_convstack import ConvStack
from .nad import NAD
from .vit_head import ViTHead

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"

# Config "type" names -> classes (the released configs use specbuild-style {"type": ..., **kwargs}).
MODULE_TYPES: dict[str, type[nn.Module]] = {
    "DINOv2Encoder": DINOv2Encoder, "NAD": NAD, "ConvStackL": ConvStackL,
    # the decoder ablation's other heads (docs/ablation.md)
    "ConvStack": ConvStack, "DPTHead": DPTHead, "ViTHead": ViTHead,
}


class CheckpointError(RuntimeError):
    """A checkpoint folder that cannot be loaded: the message names the file and the first bad key."""


def build_module(spec: dict[str, Any] | nn.Module) -> nn.Module:
    if isinstance(spec, nn.Module):
        return spec
    spec = dict(spec)
    kind = spec.pop("type", None)
    if kind not in MODULE_TYPES:
        raise ValueError(f"module config needs 'type' in {sorted(MODULE_TYPES)}, got {kind!r}")
    return MODULE_TYPES[kind](**spec)


class SurGe(nn.Module):
    def __init__(
        self,
        encoder: dict[str, Any],
        points_head: dict[str, Any] | None = None,
        remap_output: Literal["linear", "exp"] = "exp",
        concat_uv: bool | Sequence[bool] = True,
        num_tokens_range: Sequence[int] = (1024, 2802),
    ):
        super().__init__()
        if remap_output not in ("linear", "exp"):
            raise ValueError(f"remap_output must be 'linear' or 'exp', got {remap_output!r}")
        self.config = {
            "encoder": copy.deepcopy(encoder), "points_head": copy.deepcopy(points_head),
            "remap_output": remap_output, "concat_uv": concat_uv, "num_tokens_range": list(num_tokens_range),
        }
        self.encoder = build_module(encoder)
        if points_head is not None:
            self.points_head = build_module(points_head)
        self.remap_output = remap_output
        self.concat_uv = concat_uv
        self.num_tokens_range = tuple(num_tokens_range)

    # ----------------------------------------------------------------------------------------- build

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> "SurGe":
        """Builds a (randomly initialised, unless the encoder names DINOv2 ``weights``) model."""
        return cls(**config)

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, *, strict: bool = True, map_location: str | torch.device = "cpu") -> "SurGe":
        """Loads ``config.json`` + ``model.safetensors`` from a local folder (released format)."""
        directory = Path(directory).expanduser()
        config = read_config(directory / CONFIG_NAME)
        # The checkpoint holds the backbone's weights: never load DINOv2's on top.
        config["encoder"] = {**{k: v for k, v in config["encoder"].items() if k != "weights"}, "pretrained": False}
        try:
            model = cls.from_config(config)
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{directory / CONFIG_NAME}: cannot build the model: {error}") from error
        state = read_weights(directory / WEIGHTS_NAME, map_location)
        check_state_dict(model, state, directory / WEIGHTS_NAME, strict)
        model.load_state_dict(state, strict=strict)
        return model

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Writes ``config.json`` and ``model.safetensors`` (each atomically: temp file, then rename)."""
        from safetensors.torch import save_file

        directory = Path(directory).expanduser()
        directory.mkdir(parents=True, exist_ok=True)
        config = copy.deepcopy(self.config)
        config["encoder"].pop("weights", None)
        config["encoder"]["pretrained"] = False
        state = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        _write_atomically(directory / WEIGHTS_NAME, lambda path: save_file(state, str(path), metadata={"format": "pt"}))
        _write_atomically(directory / CONFIG_NAME, lambda path: path.write_text(json.dumps(config, indent=2) + "\n"))
        return directory

    @property
    def decoder(self) -> nn.Module:
        return self.points_head

    def set_grad_checkpointing(self, enable: bool = True) -> "SurGe":
        """Every block of the ViT encoder and of the decoder recomputes its activations in the backward
        instead of keeping them (timm's name): less memory for about one more forward a step, the same
        numbers. A runtime choice, not part of the checkpoint."""
        self.encoder.backbone.set_grad_checkpointing(enable)
        self.decoder.set_grad_checkpointing(enable)
        return self

    # --------------------------------------------------------------------------------------- forward

    def _remap_points(self, points: Tensor) -> Tensor:
        if self.remap_output == "linear":
            return points
        xy, z = points.split([2, 1], dim=-1)
        z = torch.exp(z)
        return torch.cat([xy * z, z], dim=-1)

    def _uv_flags(self, levels: int) -> list[bool]:
        if isinstance(self.concat_uv, Sequence):
            return list(self.concat_uv)[:levels] + [False] * max(0, levels - len(self.concat_uv))
        return [bool(self.concat_uv)] * levels

    def decoder_features(self, image: Tensor, num_tokens: int) -> list[Tensor | None]:
        """The decoder's channels-last inputs: encoder features (+ UV) at stage 1, UV at later stages."""
        batch, _, height, width = image.shape
        aspect_ratio = width / height
        rows, cols = token_grid(num_tokens, aspect_ratio)
        encoded = self.encoder(image, rows, cols)
        levels = self.points_head.num_stages
        if isinstance(encoded, (list, tuple)):
            features = [f.float().permute(0, 2, 3, 1) for f in encoded] + [None] * (levels - len(encoded))
        else:
            features = [encoded.float().permute(0, 2, 3, 1)] + [None] * (levels - 1)
        for level, with_uv in enumerate(self._uv_flags(levels)):
            if not with_uv:
                continue
            uv = normalized_view_plane_uv(cols * 2**level, rows * 2**level, aspect_ratio, torch.float32, image.device)
            uv = uv.expand(batch, -1, -1, -1)
            features[level] = uv.contiguous() if features[level] is None else torch.cat([features[level], uv], dim=-1)
        return features

    def forward(self, image: Tensor, num_tokens: int, resize_output: bool = True) -> dict[str, Tensor]:
        """image [B, 3, H, W] RGB in [0, 1] (no normalisation) -> {"points": [B, H, W, 3] fp32}, affine-invariant
        (unknown scale and z shift). With ``resize_output=False`` the map stays at 16x the token grid."""
        _check_image(image)
        height, width = image.shape[-2:]
        features = self.decoder_features(image, num_tokens)
        with torch.autocast(device_type=image.device.type, enabled=False):
            points = self.points_head.forward_channels_last(features)[-1]
            if resize_output:
                points = F.interpolate(points.permute(0, 3, 1, 2), (height, width), mode="bilinear",
                                       align_corners=False, antialias=False).permute(0, 2, 3, 1)
            return {"points": self._remap_points(points)}

    # ----------------------------------------------------------------------------------------- infer

    def resolve_num_tokens(self, num_tokens: int | Literal["min", "max"]) -> int:
        if num_tokens in ("min", "max"):
            return self.num_tokens_range[0 if num_tokens == "min" else 1]
        if not isinstance(num_tokens, int) or isinstance(num_tokens, bool) or num_tokens < 1:
            raise ValueError(f"num_tokens must be a positive int, 'min' or 'max', got {num_tokens!r}")
        return num_tokens

    @torch.inference_mode()
    def infer(
        self,
        image: Tensor,
        num_tokens: int | Literal["min", "max"] = "max",
        resize_output: bool = True,
        force_projection: bool = True,
        fov_x: float | Tensor | None = None,
        autocast_dtype: torch.dtype | None = None,
    ) -> dict[str, Tensor]:
        """Camera-space geometry from images [B, 3, H, W] (or [3, H, W]) in [0, 1].

        Returns float32 tensors on the model's device (batch dim dropped for a 3-D input):

        * ``points`` [B, H, W, 3]: OpenCV camera space (+x right, +y down, +z forward), in the model's
          relative scale (scale-invariant: no metric unit);
        * ``depth`` [B, H, W]: z of the points, same unit;
        * ``intrinsics`` [B, 3, 3]: normalised (fx, cx in image widths, fy, cy in image heights; cx = cy = 0.5);
        * ``mask`` [B, H, W] bool: finite points with positive depth.

        Focal and z shift are recovered from the predicted map (:func:`recover_focal_shift`), or only
        the shift when ``fov_x`` (degrees, horizontal) is given. ``force_projection`` recomputes the
        points from depth and intrinsics (exactly pinhole). ``autocast_dtype`` runs the encoder under
        autocast (the decoder and the geometry stay fp32).
        """
        squeeze = image.dim() == 3
        if squeeze:
            image = image[None]
        device = next(self.parameters()).device
        image = image.to(device=device, dtype=torch.float32)
        height, width = image.shape[-2:]
        aspect_ratio = width / height
        with torch.autocast(device_type=device.type, dtype=autocast_dtype or torch.bfloat16, enabled=autocast_dtype is not None):
            points = self(image, num_tokens=self.resolve_num_tokens(num_tokens), resize_output=resize_output)["points"]
        points = points.float()
        with torch.autocast(device_type=device.type, enabled=False):
            if fov_x is None:
                focal, shift = recover_focal_shift(points)
            else:
                focal = fov_x_to_focal(fov_x, aspect_ratio, like=points)
                focal = focal.expand(points.shape[0]) if focal.dim() == 0 else focal
                _, shift = recover_focal_shift(points, focal=focal)
            intrinsics = focal_to_intrinsics(focal, aspect_ratio)
            points[..., 2] += shift[..., None, None]
            depth = points[..., 2].clone()
            if force_projection:
                points = depth_to_points(depth.double(), intrinsics.double()).to(points.dtype)
            mask = torch.isfinite(points).all(-1) & (depth > 0)
        result = {"points": points, "depth": depth, "intrinsics": intrinsics, "mask": mask}
        return {k: v[0] for k, v in result.items()} if squeeze else result


def _check_image(image: Tensor) -> None:
    if not isinstance(image, Tensor):
        raise TypeError(f"image must be a torch.Tensor, got {type(image).__name__}")
    if image.dim() != 4 or image.shape[1] != 3:
        raise ValueError(f"image must be [B, 3, H, W] RGB in [0, 1], got shape {tuple(image.shape)}")
    if not image.is_floating_point():
        raise TypeError(f"image must be floating point in [0, 1], got dtype {image.dtype}")


# ------------------------------------------------------------------------------------ checkpoint I/O


def read_config(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint config not found (a checkpoint folder holds {CONFIG_NAME} and {WEIGHTS_NAME})")
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{path}: not a readable JSON config: {error}") from error
    if not isinstance(config, dict) or "encoder" not in config:
        raise CheckpointError(f"{path}: a SurGe config needs an 'encoder' entry")
    return config


def read_weights(path: Path, map_location) -> dict[str, Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint weights not found")
    try:
        return load_file(str(path), device=str(map_location))
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"{path}: not a readable safetensors file (truncated or corrupt?): {error}") from error


def check_state_dict(model: nn.Module, state: dict[str, Tensor], path: Path, strict: bool) -> None:
    """Raises CheckpointError naming the first missing, unexpected or mis-shaped key."""
    expected = model.state_dict()
    for key, value in expected.items():
        if key not in state:
            if strict:
                raise CheckpointError(f"{path}: missing key {key!r} (expected shape {tuple(value.shape)})")
            continue
        if state[key].shape != value.shape:
            raise CheckpointError(
                f"{path}: key {key!r} has shape {tuple(state[key].shape)}, the config builds {tuple(value.shape)}"
            )
    if strict:
        unexpected = [k for k in state if k not in expected]
        if unexpected:
            raise CheckpointError(f"{path}: unexpected key {unexpected[0]!r} ({len(unexpected)} keys the config does not build)")


def _write_atomically(path: Path, write) -> None:
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(handle)
    temporary = Path(temporary)
    try:
        write(temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
