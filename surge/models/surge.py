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
from pathlib import Path
from typing import Any, Literal, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry.camera import (
    depth_to_points,
    focal_shift_problem,
    focal_to_intrinsics,
    fov_x_to_focal,
    normalized_view_plane_uv,
    solve_focal_shift,
    warn_if_ill_posed,
)
from .. import validation as check
from ..inference import checks
from ..inference.buckets import grid_aspect_ratio
from ..inference.graphs import GraphCache, run_captured
from ..inference.precision import DecoderPrecision
from ..inference.precision import decoder_precision as resolve_decoder_precision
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


def build_module(spec: dict[str, Any] | nn.Module, name: str = "module") -> nn.Module:
    """An ``nn.Module`` as given, or built from ``{"type": ..., **arguments}``; errors name ``name.key``."""
    if isinstance(spec, nn.Module):
        return spec
    spec = dict(check.mapping(name, spec))
    kind = MODULE_TYPES[check.choice(f"{name}.type", spec.pop("type", None), sorted(MODULE_TYPES))]
    check.keywords(name, spec, kind)
    try:
        return kind(**spec)
    except check.InvalidArgument as error:
        raise error.within(name) from None


def uv_flags(concat_uv, stages: int | None) -> bool | list[bool]:
    """``concat_uv``: one bool for every decoder stage or a list of one per stage (never a string)."""
    if isinstance(concat_uv, (list, tuple)):
        return list(check.sequence("concat_uv", concat_uv, check.boolean, length=stages))
    return check.boolean("concat_uv", concat_uv)


UV_CHANNELS = 2  # the view-plane (u, v) appended to a stage's input where concat_uv says so
POINT_CHANNELS = 3  # x, y, z of the point map: the decoder's last output


def check_decoder_inputs(encoder: nn.Module, head: nn.Module, concat_uv: bool | list[bool]) -> None:
    """The decoder's stages take what SurGe feeds them: stage l gets the encoder's l-th feature (one
    feature when the encoder reduces its layers) plus 2 UV channels where ``concat_uv[l]``, and the last
    stage outputs the 3 point channels (a stage fed nothing may keep an unused input projection).
    Raises InvalidValue naming ``points_head.dim_in[l]`` (or ``points_head.dim_out``); decoders or
    encoders that do not report their widths are not checked."""
    inputs, features = getattr(head, "input_widths", None), getattr(encoder, "output_widths", None)
    stages = len(inputs) if inputs is not None else None
    flags = concat_uv if isinstance(concat_uv, list) else [concat_uv] * (stages or 0)
    if inputs is not None and features is not None:
        if len(features) > stages:
            raise check.InvalidValue("encoder.intermediate_layers", f"must give at most one feature per decoder stage "
                                     f"({stages}) with reduction=None", shown=f"{len(features)} features")
        for level, (given, with_uv) in enumerate(zip(inputs, flags)):
            encoded = features[level] if level < len(features) else 0
            expected = encoded + UV_CHANNELS * with_uv
            if expected and given != expected:  # a stage fed nothing may keep a projection: it is not used
                parts = [f"{encoded} encoder channels (encoder.dim_out)"] if encoded else []
                parts += [f"{UV_CHANNELS} UV channels (concat_uv)"] if with_uv else []
                name = f"points_head.dim_in[{level}]" if stages > 1 else "points_head.dim_in"
                raise check.InvalidValue(name, f"must be {expected}: SurGe feeds stage {level} {' + '.join(parts)}", given)
    output = getattr(head, "output_width", None)
    if inputs is not None and output != POINT_CHANNELS:
        name = "points_head.dim_out[-1]" if stages > 1 else "points_head.dim_out"
        raise check.InvalidValue(name, f"must be {POINT_CHANNELS}: the last stage outputs the point map (x, y, z)", output)


class SurGe(nn.Module):
    def __init__(
        self,
        encoder: dict[str, Any],
        points_head: dict[str, Any],
        remap_output: Literal["linear", "exp"] = "exp",
        concat_uv: bool | Sequence[bool] = True,
        num_tokens_range: Sequence[int] = (1024, 2802),
    ):
        """Arguments as the released ``config.json``: ``encoder`` and ``points_head`` are ``{"type": ...,
        **arguments}`` mappings (or modules), ``remap_output`` ``"exp"`` or ``"linear"``, ``concat_uv``
        a bool or one per decoder stage, ``num_tokens_range`` ``[low, high]`` ints >= 1. Every error
        names the argument (``points_head.depth``), shows the value and says what is allowed."""
        super().__init__()
        remap_output = check.choice("remap_output", remap_output, ("linear", "exp"))
        num_tokens_range = check.interval("num_tokens_range", num_tokens_range, check.at_least(1))
        encoder_module = build_module(encoder, "encoder")
        head = build_module(points_head, "points_head")
        concat_uv = uv_flags(concat_uv, getattr(head, "num_stages", None))
        check_decoder_inputs(encoder_module, head, concat_uv)
        self.config = {
            "encoder": copy.deepcopy(encoder), "points_head": copy.deepcopy(points_head),
            "remap_output": remap_output, "concat_uv": concat_uv, "num_tokens_range": list(num_tokens_range),
        }
        self.encoder = encoder_module
        self.points_head = head
        self.remap_output = remap_output
        self.concat_uv = concat_uv
        self.num_tokens_range = num_tokens_range

    # ----------------------------------------------------------------------------------------- build

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> "SurGe":
        """Builds a (randomly initialised, unless the encoder names DINOv2 ``weights``) model from a mapping
        of the constructor's arguments; an unknown or missing key is named."""
        return cls(**check.keywords("", dict(check.mapping("config", config)), cls))

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, *, strict: bool = True, map_location: str | torch.device = "cpu") -> "SurGe":
        """Loads ``config.json`` + ``model.safetensors`` from a local folder (released format)."""
        strict = check.boolean("strict", strict)
        map_location = torch_device("map_location", map_location)
        directory = Path(directory).expanduser()
        config = read_config(directory / CONFIG_NAME)
        try:
            # The checkpoint holds the backbone's weights: never load DINOv2's on top.
            encoder = check.mapping("encoder", config["encoder"])
            config["encoder"] = {**{k: v for k, v in encoder.items() if k != "weights"}, "pretrained": False}
            model = cls.from_config(check.keywords("", config, cls))
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{directory / CONFIG_NAME}: cannot build the model: {error}") from error
        state = read_weights(directory / WEIGHTS_NAME, map_location)
        check_state_dict(model, state, directory / WEIGHTS_NAME, strict)
        model.load_state_dict(state, strict=strict)
        return model

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Writes ``config.json`` and ``model.safetensors`` as one folder, atomically: both into a hidden
        staging folder, then one rename (an atomic exchange onto an existing folder). A kill at any
        point leaves the previous checkpoint or the new one, never a mix; the next save removes what an
        interrupted one left. An existing folder holding other files is refused (they would be lost)."""
        from safetensors.torch import save_file

        from ..atomic import write_folder

        config = copy.deepcopy(self.config)
        config["encoder"].pop("weights", None)
        config["encoder"]["pretrained"] = False
        state = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}

        def write(folder: Path) -> None:
            save_file(state, str(folder / WEIGHTS_NAME), metadata={"format": "pt"})
            (folder / CONFIG_NAME).write_text(json.dumps(config, indent=2) + "\n")

        return write_folder(Path(directory).expanduser(), write, owned=(CONFIG_NAME, WEIGHTS_NAME))

    @property
    def decoder(self) -> nn.Module:
        return self.points_head

    def set_grad_checkpointing(self, enable: bool = True) -> "SurGe":
        """Every block of the ViT encoder and of the decoder recomputes its activations in the backward
        instead of keeping them (timm's name): less memory for about one more forward a step, the same
        numbers. A runtime choice, not part of the checkpoint."""
        enable = check.boolean("enable", enable)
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
        return list(self.concat_uv) if isinstance(self.concat_uv, list) else [self.concat_uv] * levels

    def decoder_features(self, image: Tensor, num_tokens: int) -> list[Tensor | None]:
        """The decoder's channels-last inputs: encoder features (+ UV) at stage 1, UV at later stages."""
        aspect_ratio = image.shape[-1] / image.shape[-2]
        rows, cols = token_grid(num_tokens, aspect_ratio)
        return self._stage_inputs(self.encoder(image, rows, cols), self.view_plane_uv(rows, cols, aspect_ratio, image.device))

    def view_plane_uv(self, rows: int, cols: int, aspect_ratio: float, device) -> list[Tensor | None]:
        """Per decoder stage, the [X, Y, 2] view-plane UV of its grid (``rows 2^l x cols 2^l``) for an
        image of ``aspect_ratio``, or None where the stage takes no UV (``concat_uv``)."""
        return [
            normalized_view_plane_uv(cols * 2**level, rows * 2**level, aspect_ratio, torch.float32, device) if with_uv else None
            for level, with_uv in enumerate(self._uv_flags(self.points_head.num_stages))
        ]

    def _stage_inputs(self, encoded: Tensor | Sequence[Tensor], uv: Sequence[Tensor | None]) -> list[Tensor | None]:
        levels = self.points_head.num_stages
        if isinstance(encoded, (list, tuple)):
            features = [f.float().permute(0, 2, 3, 1) for f in encoded] + [None] * (levels - len(encoded))
        else:
            features = [encoded.float().permute(0, 2, 3, 1)] + [None] * (levels - 1)
        batch = features[0].shape[0]
        for level, stage_uv in enumerate(uv):
            if stage_uv is None:
                continue
            stage_uv = stage_uv.expand(batch, -1, -1, -1)
            features[level] = stage_uv.contiguous() if features[level] is None else torch.cat([features[level], stage_uv], dim=-1)
        return features

    def _output_points(self, raw: Tensor, size: tuple[int, int] | None) -> Tensor:
        """The decoder's raw output [B, X, Y, 3] resized bilinearly to ``size`` (None: kept), then remapped."""
        with torch.autocast(device_type=raw.device.type, enabled=False):
            if size is not None:
                raw = F.interpolate(raw.permute(0, 3, 1, 2), tuple(size), mode="bilinear",
                                    align_corners=False, antialias=False).permute(0, 2, 3, 1)
            return self._remap_points(raw)

    def forward(self, image: Tensor, num_tokens: int, resize_output: bool = True) -> dict[str, Tensor]:
        """image [B, 3, H, W] RGB in [0, 1] (no normalisation) -> {"points": [B, H, W, 3] fp32}, affine-invariant
        (unknown scale and z shift). With ``resize_output=False`` the map stays at 16x the token grid."""
        _check_image(image)
        num_tokens = check.integer_at_least("num_tokens", num_tokens, 1)
        resize_output = check.boolean("resize_output", resize_output)
        height, width = image.shape[-2:]
        rows, cols = token_grid(num_tokens, width / height)
        checks.check_token_grid(rows, cols, self._decoder_limits()[0], num_tokens, width / height, (height, width), None)
        features = self.decoder_features(image, num_tokens)
        with torch.autocast(device_type=image.device.type, enabled=False):
            raw = self.points_head.forward_channels_last(features)[-1]
        return {"points": self._output_points(raw, image.shape[-2:] if resize_output else None)}

    # ----------------------------------------------------------------------------------------- infer

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def graph_cache(self) -> GraphCache:
        """The CUDA graphs ``infer`` captured (one per input signature); ``graph_cache.clear()`` drops them.
        Moving or casting the model (``.to``, ``.half``, ...) and ``load_state_dict`` clear it."""
        cache = self.__dict__.get("_graph_cache")
        if cache is None:
            cache = self.__dict__["_graph_cache"] = GraphCache()
            self.register_load_state_dict_post_hook(lambda module, _: module.graph_cache.clear())
        return cache

    @graph_cache.setter
    def graph_cache(self, cache: GraphCache) -> None:
        if not isinstance(cache, GraphCache):
            raise TypeError(f"graph_cache must be a surge.inference.GraphCache, got {type(cache).__name__}")
        self.graph_cache  # registers the clearing hook once
        self.__dict__["_graph_cache"] = cache

    def _apply(self, fn, recurse: bool = True):
        if "_graph_cache" in self.__dict__:
            self.__dict__["_graph_cache"].clear()  # captures point at the tensors being replaced
        return super()._apply(fn, recurse)

    def resolve_num_tokens(self, num_tokens: int | Literal["min", "max"]) -> int:
        return checks.num_tokens(num_tokens, self.num_tokens_range)

    def token_grid_for(
        self,
        height: int,
        width: int,
        num_tokens: int | Literal["min", "max"] = "max",
        *,
        batch: int = 1,
        decoder_precision: str | None = None,
        cuda_graphs: bool = False,
    ) -> tuple[int, int]:
        """The (rows, cols) token grid ``infer`` runs an H x W image on, given the same arguments (with
        CUDA graphs in use, the grid of the image's aspect-ratio bucket). ValueError when ``num_tokens``
        is above the model's ``num_tokens_range`` (the message says what it would cost), gives a grid
        smaller than the decoder's window or needs more memory than the device has; the message names
        the range allowed for this image."""
        height, width = checks.image_size(height, width)
        budget = self.resolve_num_tokens(num_tokens)
        precision = resolve_decoder_precision(decoder_precision, self.device)
        aspect_ratio = grid_aspect_ratio(width / height, self._graphs_for(cuda_graphs) is not None)
        min_grid, widths = self._decoder_limits()
        memory = checks.memory_bytes(self.device)

        def needed(n: int) -> int:
            return checks.needed_bytes(widths, *token_grid(n, aspect_ratio), batch, precision.element_size, height * width)

        checks.budget_in_range(budget, self.num_tokens_range, needed, (height, width))
        rows, cols = token_grid(budget, aspect_ratio)
        checks.check_token_grid(rows, cols, min_grid, budget, aspect_ratio, (height, width),
                                (lambda n: needed(n) <= memory) if memory else None, self.num_tokens_range)
        return rows, cols

    def _graphs_for(self, cuda_graphs: bool) -> GraphCache | None:
        """The graph cache when ``cuda_graphs`` asks for it and it can capture on the model's device."""
        return self.graph_cache if cuda_graphs and self.graph_cache.supports(self.device) else None

    def _decoder_limits(self) -> tuple[tuple[int, int], list[int]]:
        """(smallest token grid the decoder runs on, activation elements a token per stage) -- counted
        once per encoder/decoder pair, since walking the modules costs host time at every call."""
        key = (id(self.encoder), id(self.points_head))
        cached = self.__dict__.get("_limits")
        if cached is None or cached[0] != key:
            widths = [checks.activation_elements_per_token(level) for level in checks.decoder_levels(self.points_head)]
            widths[0] = max(widths[0], checks.activation_elements_per_token(self.encoder))
            cached = self.__dict__["_limits"] = (key, (checks.minimum_token_grid(self.points_head), widths))
        return cached[1]

    @torch.inference_mode()
    def infer(
        self,
        image: Tensor,
        num_tokens: int | Literal["min", "max"] = "max",
        resize_output: bool = True,
        force_projection: bool = True,
        fov_x: float | Tensor | None = None,
        autocast_dtype: torch.dtype | None = None,
        *,
        decoder_precision: str | None = None,
        cuda_graphs: bool = True,
    ) -> dict[str, Tensor]:
        """Camera-space geometry from images [B, 3, H, W] (or [3, H, W]): uint8 (0..255) or floating
        point in [0, 1]; each side >= 2 pixels.

        Returns float32 tensors on the model's device (batch dim dropped for a 3-D input):

        * ``points`` [B, H, W, 3]: OpenCV camera space (+x right, +y down, +z forward), in the model's
          relative scale (scale-invariant: no metric unit);
        * ``depth`` [B, H, W]: z of the points, same unit;
        * ``intrinsics`` [B, 3, 3]: normalised (fx, cx in image widths, fy, cy in image heights; cx = cy = 0.5);
        * ``mask`` [B, H, W] bool: finite points with positive depth.

        ``num_tokens``: the encoder's budget (an int up to the high end of the checkpoint's
        ``num_tokens_range``, or its ``"min"``/``"max"``); the token grid must hold the decoder's attention
        window and fit in memory (:meth:`token_grid_for`).
        Focal and z shift are recovered from the predicted map (:func:`recover_focal_shift`), or only
        the shift when ``fov_x`` (degrees, horizontal, in (0, 180); a number or one per image) is given.
        ``force_projection`` recomputes the points from depth and intrinsics (exactly pinhole).
        ``autocast_dtype`` (None, ``torch.bfloat16``, ``torch.float16``) runs the encoder under autocast.
        ``decoder_precision``: ``"fp32-strict"``, ``"fp32"``, ``"tf32"`` or ``"bf16"``
        (:mod:`surge.inference.precision`); None picks the device's default (tf32 on CUDA, fp32 on the
        CPU). ``cuda_graphs``: on a CUDA device, run encoder and decoder as one CUDA graph per token
        grid and batch size, captured on the first call (:attr:`graph_cache`); the token grid then
        snaps to its aspect-ratio bucket (:mod:`surge.inference.buckets`). No effect on a CPU.
        """
        device = self.device
        images, squeeze = checks.image_batch(image)
        for name, value in (("resize_output", resize_output), ("force_projection", force_projection), ("cuda_graphs", cuda_graphs)):
            checks.flag(value, name)
        encoder_dtype = checks.autocast_dtype(autocast_dtype)
        precision = resolve_decoder_precision(decoder_precision, device)
        batch, _, height, width = images.shape
        fov = checks.fov_x(fov_x, batch)
        rows, cols = self.token_grid_for(height, width, num_tokens, batch=batch, decoder_precision=precision.name,
                                         cuda_graphs=cuda_graphs)
        checks.image_range(images)
        images = images.to(device)
        images = images.float() / 255 if images.dtype == torch.uint8 else images.float()
        # One memory layout for every input: resampling and convolution pick kernels by layout, and
        # on some CPUs those round differently (channels_last against NCHW differed by 2e-6).
        images = images.contiguous()
        raw = self._grid_points(images, rows, cols, encoder_dtype, precision, self._graphs_for(cuda_graphs))
        points = self._output_points(raw, (height, width) if resize_output else None)
        result = self._camera_geometry(points, fov, force_projection, width / height, self._graphs_for(cuda_graphs))
        return {k: v[0] for k, v in result.items()} if squeeze else result

    def _grid_points(self, image: Tensor, rows: int, cols: int, encoder_dtype: torch.dtype | None,
                     precision: DecoderPrecision, graphs: GraphCache | None) -> Tensor:
        """The decoder's raw output [B, 16 rows, 16 cols, 3] (fp32, before resize and remap): the image
        resampled to the encoder's input size, then encoder and decoder -- as one captured call where
        ``graphs`` is given (its inputs: the resampled image and the UV of the stages that take it)."""
        device = image.device
        resized = self.encoder.resize_input(image, rows, cols)
        uv = self.view_plane_uv(rows, cols, image.shape[-1] / image.shape[-2], device)
        uv_levels, levels = [level for level, u in enumerate(uv) if u is not None], len(uv)

        # A capture keeps this function: it refers to no tensor of this call (no image, no UV).
        def encode_decode(resized: Tensor, *stage_uv: Tensor) -> Tensor:
            by_level = dict(zip(uv_levels, stage_uv))
            with torch.autocast(device.type, dtype=encoder_dtype or torch.bfloat16,
                                enabled=encoder_dtype is not None, cache_enabled=False):
                encoded = self.encoder(resized, rows, cols)
            features = self._stage_inputs(encoded, [by_level.get(level) for level in range(levels)])
            with precision.scope(device):
                return self.points_head.forward_channels_last(features)[-1].float()

        inputs = [resized, *(uv[level] for level in uv_levels)]
        settings = ("encoder+decoder", rows, cols, encoder_dtype, precision.name, self.training)
        return run_captured(graphs, encode_decode, inputs, settings)

    def _camera_geometry(self, points: Tensor, fov: Tensor | None, force_projection: bool, aspect_ratio: float,
                         graphs: GraphCache | None = None) -> dict[str, Tensor]:
        """Focal and shift from the (fp32) point map, or the shift alone for a known ``fov`` [B] (degrees).
        The solve runs on the map downsampled to 64 x 64 whatever the image size: one capture serves all."""
        with torch.autocast(device_type=points.device.type, enabled=False):
            known = None if fov is None else fov_x_to_focal(fov, aspect_ratio, like=points)
            problem = [t for t in focal_shift_problem(points, focal=known) if t is not None]
            focal, shift, ill_posed = run_captured(graphs, _solve_focal_shift, problem, ("focal-shift", known is not None))
            warn_if_ill_posed(ill_posed)  # on the host, after the (captured) solve
            focal, shift = focal.to(points.dtype), shift.to(points.dtype)
            intrinsics = focal_to_intrinsics(focal, aspect_ratio)
            points[..., 2] += shift[..., None, None]
            depth = points[..., 2].clone()
            if force_projection:
                points = depth_to_points(depth.double(), intrinsics.double()).to(points.dtype)
            mask = torch.isfinite(points).all(-1) & (depth > 0)
        return {"points": points, "depth": depth, "intrinsics": intrinsics, "mask": mask}


def torch_device(name: str, value) -> torch.device:
    """A ``torch.device`` or a string naming one (``"cpu"``, ``"cuda"``, ``"cuda:1"``)."""
    if isinstance(value, torch.device):
        return value
    if not isinstance(value, str):
        raise check.InvalidType(name, "must be a torch.device or a device string such as 'cpu' or 'cuda:1'", value)
    try:
        return torch.device(value)
    except (RuntimeError, ValueError):
        raise check.InvalidValue(name, "must name a torch device such as 'cpu', 'cuda' or 'cuda:1'", value) from None


def _solve_focal_shift(xyz: Tensor, target: Tensor, weight: Tensor, fixed_focal: Tensor | None = None):
    return solve_focal_shift(xyz, target, weight, fixed_focal)


def _check_image(image: Tensor) -> None:
    """``forward``'s image: a floating-point [B, 3, H, W] tensor with B, H and W >= 1 (its values are the
    caller's: the training loop's batches are not range-checked at every step)."""
    if not isinstance(image, Tensor):
        raise check.InvalidType("image", "must be a torch.Tensor [B, 3, H, W]", shown=type(image).__name__)
    if image.dim() != 4 or image.shape[1] != 3:
        raise check.InvalidValue("image", "must be [B, 3, H, W] RGB in [0, 1]", shown=f"shape {tuple(image.shape)}")
    if not image.is_floating_point():
        raise check.InvalidType("image", "must be floating point in [0, 1]", shown=f"dtype {image.dtype}")
    if min(image.shape[0], image.shape[2], image.shape[3]) < 1:
        raise check.InvalidValue("image", "must hold at least one image of at least 1 x 1 pixels (B, H, W >= 1)",
                                 shown=f"shape {tuple(image.shape)}")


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


def _dtype_kind(dtype: torch.dtype) -> str:
    if dtype.is_complex:
        return "complex"
    if dtype.is_floating_point:
        return "floating point"
    return "bool" if dtype == torch.bool else "integer"


def check_state_dict(model: nn.Module, state: dict[str, Tensor], path: Path, strict: bool) -> None:
    """Raises CheckpointError naming the first missing, unexpected, mis-shaped or wrong-kind key (an int32
    tensor where the model has a float weight; fp16 for fp32 is a precision change and loads)."""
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
        if _dtype_kind(state[key].dtype) != _dtype_kind(value.dtype):
            raise CheckpointError(
                f"{path}: key {key!r} holds {state[key].dtype} values, the model's tensor is {value.dtype} "
                f"({_dtype_kind(value.dtype)}: a checkpoint may change a tensor's precision, not its kind)"
            )
    if strict:
        unexpected = [k for k in state if k not in expected]
        if unexpected:
            raise CheckpointError(f"{path}: unexpected key {unexpected[0]!r} ({len(unexpected)} keys the config does not build)")
