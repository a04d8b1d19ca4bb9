"""Small layers shared by the decoders: LayerScale, norm/activation factories, the 2x upsampler and the
decoder interfaces (``PointDecoder``, ``SingleLevelDecoder``, ``StagedDecoder``).

Parameter names follow the released SurGe implementation (``gamma``, ``resample``, ``refine``) so
that its checkpoints load with ``strict=True``.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.modules import module as torch_module

from surge_ops._autocast import compute_dtype_of

from .. import validation as check
from . import weight_casts
from .token_grid import minimum_token_grid

UPSAMPLE_MODES = ("conv_transpose", "pixel_shuffle", "nearest", "bilinear")
PADDING_MODES = ("zeros", "reflect", "replicate", "circular")
NORM_LAYERS = (None, "layer_norm", "rms_norm")


def per_stage(name: str, value, count: int, item: Callable[[str, object], object], unit: str = "stage") -> list:
    """A per-stage argument: one value for every stage, or a list of ``count`` (``name[i]`` each)."""
    if isinstance(value, (list, tuple)):
        if len(value) != count:
            raise check.InvalidValue(name, f"must be one value or a list of one per {unit} ({count})", value)
        return [item(f"{name}[{i}]", v) for i, v in enumerate(value)]
    return [item(name, value)] * count


def optional_width(name: str, value) -> int | None:
    """A channel count (int >= 1) or None (no such layer)."""
    return check.optional(check.integer_at_least, name, value, 1)


def odd_kernel(name: str, value) -> int:
    """A 'same'-padded conv kernel: an odd int >= 1 (padding k // 2 keeps the size only for odd k)."""
    value = check.integer_at_least(name, value, 1)
    if value % 2 == 0:
        raise check.InvalidValue(name, "must be an odd int (the conv pads k // 2 to keep the map's size)", value)
    return value


def check_decoder_widths(dim_in, dim_out, embed_dim) -> tuple[list, list, tuple]:
    """The widths every staged decoder takes: ``embed_dim`` per stage, ``dim_in``/``dim_out`` per stage
    (None: no input feature / no output projection; the first stage needs an input)."""
    embed_dim = check.sequence("embed_dim", embed_dim, check.at_least(1), min_length=1)
    count = len(embed_dim)
    dim_in = per_stage("dim_in", dim_in, count, optional_width)
    dim_out = per_stage("dim_out", dim_out, count, optional_width)
    if dim_in[0] is None:
        raise check.InvalidValue("dim_in[0]", "must be an int >= 1: the first stage needs an input feature", None)
    return dim_in, dim_out, embed_dim


def check_upsampling(count: int, mode, refine_kernel_size, padding_mode="zeros") -> dict[str, list]:
    """The upsampler's per-transition arguments (one between each pair of stages), checked, plus None
    for the last stage."""
    transitions = count - 1
    return {
        "upsample_mode": per_stage("upsample_mode", mode, transitions,
                                   lambda n, v: check.choice(n, v, UPSAMPLE_MODES)) + [None],
        "upsample_refine_kernel_size": per_stage("upsample_refine_kernel_size", refine_kernel_size, transitions,
                                                 lambda n, v: check.optional(odd_kernel, n, v)) + [None],
        "upsample_refine_padding_mode": per_stage("upsample_refine_padding_mode", padding_mode, transitions,
                                                  lambda n, v: check.choice(n, v, PADDING_MODES)) + [None],
    }


def linear_width(layer: nn.Module | None, side: str) -> int | None:
    """A projection's input (``side="in"``) or output width; None for no projection (None, Identity)."""
    if isinstance(layer, nn.Linear):
        return layer.in_features if side == "in" else layer.out_features
    if isinstance(layer, nn.modules.conv._ConvNd):
        return layer.in_channels if side == "in" else layer.out_channels
    return None


def hooked(*modules: nn.Module) -> bool:
    """Whether a forward (pre-)hook would see these modules' calls: theirs or a global one."""
    if torch_module._global_forward_hooks or torch_module._global_forward_pre_hooks:
        return True
    return any(m._forward_hooks or m._forward_pre_hooks for m in modules)


def linear_relu(linear: nn.Linear, x: Tensor) -> Tensor:
    """``relu(linear(x))`` for a Linear with a bias, as one op at inference: the GEMM applies the bias
    and the ReLU to its accumulator (cuBLASLt's bias + ReLU epilogue on a GPU), so the hidden tensor
    is written once and never read back by a ReLU kernel. The same values as the two calls (the ReLU
    commutes with the rounding to x's dtype). With autograd recording (the fused op has no
    derivative), under torch.compile (which fuses on its own), for a Linear without bias, or where
    the operands are not all in the GEMM's dtype already (autocast then casts them for the Linear: it
    casts the fused op's operands on the CPU, not on CUDA) it is the two calls, the ReLU in place as
    the MLP's own (nothing else reads the Linear's output)."""
    weight, bias = linear.weight, linear.bias
    if bias is None or torch.compiler.is_compiling() or (
            torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad or bias.requires_grad)):
        return F.relu(linear(x), inplace=True)
    weight, bias = weight_casts.autocast_weight(weight), weight_casts.autocast_weight(bias)
    if not x.dtype == weight.dtype == bias.dtype == compute_dtype_of(x):
        return F.relu(linear(x), inplace=True)
    flat = x.reshape(-1, x.shape[-1])
    return torch._addmm_activation(bias, flat, weight.t()).view(*x.shape[:-1], weight.shape[0])


class LayerScale(nn.Module):
    """Per-channel scale on the last dim (timm's LayerScale, parameter ``gamma``)."""

    def __init__(self, dim: int, init_values: float = 1e-5):
        super().__init__()
        self.gamma = nn.Parameter(init_values * torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


def make_norm_layer(norm_layer: str | None, channels: int) -> nn.Module:
    """``None`` (the released NAD: no pre-attention / pre-FFN norm), ``"layer_norm"`` or ``"rms_norm"``."""
    factories = {
        None: lambda: nn.Identity(),
        "layer_norm": lambda: nn.LayerNorm(channels, eps=1e-6),
        "rms_norm": lambda: nn.RMSNorm(channels, eps=1e-6),
    }
    return factories[check.choice("norm_layer", norm_layer, NORM_LAYERS)]()


# ReLU in place: it follows a Linear whose output nothing else reads (the Linear's backward needs its
# input, ReLU's its output), so eager inference keeps one hidden-size tensor alive instead of two
# (128 MiB in bf16 at the NAD's 512^2 x 256 stage, the peak of its forward).
ACTIVATIONS = {"relu": functools.partial(nn.ReLU, inplace=True), "elu": nn.ELU, "gelu": nn.GELU}


def make_activation(act_layer: str | Callable[[], nn.Module]) -> nn.Module:
    if callable(act_layer):
        return act_layer()
    return ACTIVATIONS[check.choice("act_layer", act_layer, ACTIVATIONS)]()


class PixelShuffle2d(nn.Module):
    """Linear to ``out * s * s`` channels, then depth-to-space (a ConvTranspose2d without shared bias)."""

    def __init__(self, in_channels: int, out_channels: int, scale_factor: int):
        super().__init__()
        self.scale_factor = scale_factor
        self.proj = weight_casts.Linear(in_channels, out_channels * scale_factor**2)
        with torch.no_grad():
            taps = self.proj.weight.view(scale_factor, scale_factor, out_channels, in_channels)
            taps[:] = taps[:1, :1].clone()

    def forward(self, x: Tensor) -> Tensor:
        x = x.permute(0, 2, 3, 1)
        b, h, w, _ = x.shape
        s = self.scale_factor
        x = self.proj(x).reshape(b, h, w, s, s, -1)
        x = x.permute(0, 1, 3, 2, 4, 5).reshape(b, h * s, w * s, -1)
        return x.permute(0, 3, 1, 2)


class UpsampleBlock(nn.Module):
    """2x upsampling of a channels-last map [B, X, Y, C_in] -> [B, 2X, 2Y, C_out].

    ``conv_transpose`` (the paper's): ConvTranspose2d(k=2, s=2) with its 2x2 taps initialised
    equal (so it starts as nearest-neighbour upsampling), then a ``refine`` conv. The convs run on a
    channels-last NCHW view, so the permutes on either side are free.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        mode: str = "conv_transpose",
        scale_factor: int = 2,
        refine_kernel_size: int | None = 3,
        refine_padding_mode: str = "zeros",
    ):
        super().__init__()
        if mode == "conv_transpose":
            self.resample = weight_casts.ConvTranspose2d(in_channels, out_channels, kernel_size=scale_factor, stride=scale_factor)
            with torch.no_grad():
                self.resample.weight[:] = self.resample.weight[:, :, :1, :1].clone()
            resampled_channels = out_channels
        elif mode == "pixel_shuffle":
            self.resample = PixelShuffle2d(in_channels, out_channels, scale_factor)
            resampled_channels = out_channels
        elif mode in ("nearest", "bilinear"):
            align = False if mode == "bilinear" else None
            self.resample = nn.Upsample(scale_factor=scale_factor, mode=mode, align_corners=align)
            resampled_channels = in_channels
        else:
            raise check.InvalidValue("upsample_mode", f"must be one of {', '.join(map(repr, UPSAMPLE_MODES))}", mode)
        if refine_kernel_size is None:
            if resampled_channels != out_channels:
                raise check.InvalidValue(
                    "upsample_refine_kernel_size", f"must be an odd int: upsample_mode {mode!r} keeps {resampled_channels} "
                    f"channels and needs a refine conv to reach {out_channels}", None)
            self.refine = nn.Identity()
        else:
            self.refine = weight_casts.Conv2d(
                resampled_channels, out_channels, kernel_size=refine_kernel_size,
                padding=refine_kernel_size // 2, padding_mode=refine_padding_mode,
            )

    def forward(self, x: Tensor) -> Tensor:
        x = self.refine(self.resample(x.permute(0, 3, 1, 2)))
        return x.contiguous(memory_format=torch.channels_last).permute(0, 2, 3, 1)


def run_block(block: nn.Module, *args, checkpointed: bool):
    """``block(*args)``; with ``checkpointed`` (and autograd recording) its activations are not kept for
    the backward but recomputed there (``torch.utils.checkpoint``, non-reentrant)."""
    if checkpointed and torch.is_grad_enabled():
        from torch.utils.checkpoint import checkpoint

        return checkpoint(block, *args, use_reentrant=False)
    return block(*args)


class PointDecoder(nn.Module):
    """What ``SurGe`` needs of a decoder (``points_head``): ``num_stages`` inputs, one per resolution
    level l (the token grid times 2^l), given channels-last to ``forward_channels_last``, whose last
    output is the point map at 16x the token grid; and ``set_grad_checkpointing``. ``forward`` is the
    released NCHW interface around ``forward_channels_last``."""

    @property
    def num_stages(self) -> int:
        raise NotImplementedError

    def set_grad_checkpointing(self, enable: bool = True) -> "PointDecoder":
        raise NotImplementedError

    def forward_channels_last(self, features: Sequence[Tensor | None]) -> list[Tensor | None]:
        raise NotImplementedError

    @property
    def input_widths(self) -> list[int | None] | None:
        """Channels each stage's input feature must have (None: the stage takes none), or None where
        the decoder does not say (SurGe then skips its width check)."""
        return None

    @property
    def output_width(self) -> int | None:
        """Channels of the last stage's output (the point map's), or None where there is none / unknown."""
        return None

    def level_modules(self) -> list[nn.Module]:
        """The modules that run at each resolution level l (the token grid times 2^l), coarsest first:
        what the token-budget checks walk (``surge.inference.checks``). One level unless a subclass
        says otherwise."""
        return [self]

    @property
    def smallest_grid(self) -> tuple[int, int]:
        """The smallest stage-1 token grid (rows, cols) the decoder runs on: every neighbourhood
        attention of level l needs ``kernel_size * dilation`` tokens per axis of the grid times 2^l
        (``surge.models.token_grid.minimum_token_grid``)."""
        return minimum_token_grid(self)

    def _check_features(self, features: Sequence[Tensor | None]) -> None:
        if len(features) != self.num_stages:
            raise ValueError(f"{type(self).__name__} has {self.num_stages} stages but got {len(features)} features")

    def forward(self, in_features: Sequence[Tensor | None]) -> list[Tensor | None]:
        """The released interface: features [..., C, H, W] (NCHW, any leading batch dims) in and out."""
        first = next(x for x in in_features if x is not None)
        batch_shape = first.shape[:-3]
        channels_last = [
            None if x is None else x.reshape(-1, *x.shape[-3:]).permute(0, 2, 3, 1).contiguous() for x in in_features
        ]
        outputs = self.forward_channels_last(channels_last)
        return [None if x is None else x.permute(0, 3, 1, 2).unflatten(0, batch_shape) for x in outputs]


class SingleLevelDecoder(PointDecoder):
    """A decoder that reads one input, the encoder features (+ UV) at the token grid; its blocks run
    through ``run_block(..., checkpointed=self.grad_checkpointing)``."""

    grad_checkpointing = False

    @property
    def num_stages(self) -> int:
        return 1

    def set_grad_checkpointing(self, enable: bool = True) -> "SingleLevelDecoder":
        self.grad_checkpointing = bool(enable)
        return self


class StagedDecoder(PointDecoder):
    """What NAD and ConvStack-L share: a list of ``stages``, each taking its input features and the
    previous stage's upsampled running features and returning (stage output, next running features).
    Subclasses build ``self.stages``; parameter names are theirs alone. Each stage's blocks run through
    ``run_block(..., checkpointed=stage.grad_checkpointing)``."""

    stages: nn.ModuleList

    def set_grad_checkpointing(self, enable: bool = True) -> "StagedDecoder":
        """Recompute each block's activations in the backward instead of keeping them (timm's name):
        a training step keeps only the blocks' inputs, for about one more forward of compute. Outputs
        and gradients are unchanged; a runtime choice, not part of the checkpoint."""
        enable = check.boolean("enable", enable)
        for stage in self.stages:
            stage.grad_checkpointing = enable
        return self

    @property
    def num_stages(self) -> int:
        return len(self.stages)

    @property
    def input_widths(self) -> list[int | None]:
        return [linear_width(stage.input_projection, "in") for stage in self.stages]

    @property
    def output_width(self) -> int | None:
        return linear_width(self.stages[-1].output_projection, "out")

    def level_modules(self) -> list[nn.Module]:
        return list(self.stages)

    def forward_channels_last(self, features: Sequence[Tensor | None]) -> list[Tensor | None]:
        """features[l]: [B, X_l, Y_l, dim_in[l]] or None -> outputs[l]: [B, X_l, Y_l, dim_out[l]] or None."""
        self._check_features(features)
        outputs, x = [], None
        for stage, feature in zip(self.stages, features):
            output, x = stage(feature, x)
            outputs.append(output)
        return outputs
