"""Neighborhood Attention Decoder (paper section 3.1; the released ``NAD`` head).

Stages l = 1..5 of widths ``embed_dim`` (1024, 512, 256, 128, 64), ``depth`` NAD blocks each.
A stage adds ``input_projection(feature_l)`` to its running features, runs its blocks, optionally
emits ``output_projection(x)`` and upsamples 2x (ConvTranspose2d 2x2 + 3x3 conv) into the next
stage's width. A NAD block is ``x + attn(x)`` then ``x + mlp(x)``: no pre-norms, QK LayerNorm,
axial RoPE (temperature ``max(1, k_eff / pi)``) and 2-D neighborhood attention (k = 9).

Features stay channels-last ``[B, X, Y, C]`` throughout: every Linear acts on the last dim, and the
upsampler's convs see a channels-last NCHW view. ``NAD.forward`` takes and returns NCHW tensors like
the released module (permuted views, no copies for channels-last inputs);
``forward_channels_last`` is the same without the permutes.

How the blocks run is one frozen setting, :class:`NADExecution`, set at once with
:meth:`NAD.set_execution` (``dataclasses.replace(nad.execution, ...)`` for a change). On a GPU the
blocks of the wide-map stages (up to ``block_max_width`` channels, ``FUSED_BLOCK_MAX_WIDTH`` by
default) run as one ``surge_ops.nad_block`` call each: at 64 channels in 16 bits one Triton kernel
for the whole block, otherwise cuBLAS's qkv Linear, the fused attention core and the fused block
tail; either way a backward that recomputes the block from its input, so that training keeps one
tensor per block there. With the fused block off (the per-op path, and the default on the CPU), the
block is its modules: attention through the fused ``surge_ops.na2d_qknorm_rope``
(``fused_attention``) or the unfused path (LayerNorm modules, ``surge_ops.qknorm_rope.rope``,
``surge_ops.na2d``); with ``fused_tail`` a block's ``proj``, MLP and both residual sums run as one
``surge_ops.proj_residual_mlp`` call. Parameter names are the released ones.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Sequence

import torch
from torch import Tensor, nn

import surge_ops
from surge_ops._checks import pair
from surge_ops.qknorm_rope.rope import apply_rope, rope_tables

from .. import validation as check
from . import weight_casts
from .layers import (
    ACTIVATIONS,
    NORM_LAYERS,
    LayerScale,
    StagedDecoder,
    UpsampleBlock,
    check_decoder_widths,
    check_upsampling,
    hooked,
    linear_relu,
    make_activation,
    make_norm_layer,
    per_stage,
    run_block,
)

DEFAULT_ROPE_TEMPERATURE_SCALE = 1.0 / math.pi
# Blocks up to this width run as one surge_ops.nad_block call by default on a GPU: on an H100 (bf16,
# batch 1, device time, benchmarks/results/nad_block_*) it beat the module chain there, forward
# (0.35 against 0.61 ms at 512^2 x 64, 0.22 against 0.33 at 256^2 x 128) and forward + backward with
# its recomputing backward (2.31 against 2.82, 1.46 against 1.53 ms); at 128^2 x 256 and 64^2 x 512 the
# recompute made training slower (0.93 against 0.81, 0.60 against 0.48 ms) for no forward gain.
FUSED_BLOCK_MAX_WIDTH = 128


@dataclasses.dataclass(frozen=True)
class NADExecution:
    """How a NAD runs its blocks: runtime choices, not part of the checkpoint (one value for the whole
    decoder, :meth:`NAD.set_execution`). A backend of ``None`` is the op's automatic choice.

    * ``fused_block``: each block as one ``surge_ops.nad_block`` call (``block_backend``), for the
      blocks it can compute up to ``block_max_width`` channels, where it measured faster (a GPU) or
      wherever ``block_backend`` names a backend (on the CPU its recomputing backward would cost a
      forward for nothing). 256 also fuses the 128^2 stage: one tensor per block there in training
      instead of the per-op path's qkv, attention output and MLP hidden, for a slower backward.
    * the per-op path of the other blocks: ``fused_attention`` (``surge_ops.na2d_qknorm_rope``, else
      LayerNorm + RoPE + ``surge_ops.na2d``) on ``attention_backend``, and ``fused_tail`` (proj +
      residual + MLP + residual as one ``surge_ops.proj_residual_mlp`` call, for blocks without norms,
      LayerScales or another activation) on ``tail_backend``.
    * ``natten_torch_compile``: NATTEN's ``torch_compile`` for the unfused attention's 16-bit calls
      (``surge_ops.na2d`` hands it to natten where natten runs the call: its compiled flex attention,
      which natten makes opt-in with ``natten.allow_flex_compile``; the benchmarks set it).
    """

    fused_block: bool = True
    block_backend: str | None = None
    block_max_width: int = FUSED_BLOCK_MAX_WIDTH
    fused_attention: bool = True
    attention_backend: str | None = None
    fused_tail: bool = False
    tail_backend: str | None = None
    natten_torch_compile: bool = False

    def __post_init__(self):
        for name in ("fused_block", "fused_attention", "fused_tail", "natten_torch_compile"):
            check.boolean(name, getattr(self, name))
        for name in ("block_backend", "attention_backend", "tail_backend"):
            check.optional(check.string, name, getattr(self, name))
        check.integer_at_least("block_max_width", self.block_max_width, 1)

    def changed(self, **changes) -> "NADExecution":
        """A copy with the ``changes`` that are not None (the ``set_*`` wrappers' rule: None leaves a field as is)."""
        changes = {name: value for name, value in changes.items() if value is not None}
        return dataclasses.replace(self, **changes) if changes else self


def effective_rope_temperature(kernel_size, dilation, temperature_scale: float) -> float:
    """The released rule: ``max(1, scale * max_axis(dilation * (kernel - 1) + 1))``."""
    extent = max(d * (k - 1) + 1 for k, d in zip(pair(kernel_size, "kernel_size", int), pair(dilation, "dilation", int)))
    return max(1.0, temperature_scale * float(extent))


@functools.lru_cache(maxsize=None)
def _fused_rope_temperature(kernel_size: tuple[int, int], dilation: tuple[int, int]) -> float:
    """The temperature the fused op implements; asked by every block on every forward (``can_fuse``)."""
    return effective_rope_temperature(kernel_size, dilation, DEFAULT_ROPE_TEMPERATURE_SCALE)


class NeighborhoodAttention2d(nn.Module):
    """qkv Linear -> (QK LayerNorm, RoPE, neighborhood attention) -> proj Linear, on [B, X, Y, C]."""

    def __init__(
        self,
        embed_dim: int,
        num_heads: int,
        kernel_size: int | tuple[int, int],
        dilation: int | tuple[int, int] = 1,
        qkv_bias: bool = True,
        qk_scale: float | None = None,
        qk_norm: bool = False,
        proj_drop: float = 0.0,
        rope_temperature: float | None = None,
    ):
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.head_dim = embed_dim // num_heads
        self.scale = qk_scale or self.head_dim**-0.5
        self.kernel_size = pair(kernel_size, "kernel_size", int)
        self.dilation = pair(dilation, "dilation", int)
        self.rope_temperature = rope_temperature
        self.qk_norm = qk_norm
        self.q_norm = nn.LayerNorm(self.head_dim, eps=1e-6) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=1e-6) if qk_norm else nn.Identity()
        self.qkv = weight_casts.Linear(embed_dim, embed_dim * 3, bias=qkv_bias)
        self.proj = weight_casts.Linear(embed_dim, embed_dim)
        self.proj_drop = nn.Dropout(proj_drop)
        self.execution = NADExecution()  # set with its block's (NADBlock.set_execution)

    @property
    def fused(self) -> bool:
        return self.execution.fused_attention

    @property
    def backend(self) -> str | None:
        return self.execution.attention_backend

    @property
    def can_fuse(self) -> bool:
        """The fused op implements QK LayerNorm with the released window-matched RoPE temperature."""
        if not self.qk_norm:
            return False
        if self.rope_temperature is None:
            return True
        fused_temperature = _fused_rope_temperature(tuple(self.kernel_size), tuple(self.dilation))
        return self.rope_temperature == fused_temperature

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None) -> Tensor:
        return self.proj_drop(self.proj(self.attend(x, rope)))

    @property
    def runs_fused(self) -> bool:
        """The fused op computes this module's attention (else the unfused path, which reads the RoPE tables)."""
        return self.execution.fused_attention and self.can_fuse

    def attend(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """The attention core's ``[B, X, Y, C]`` output, before ``proj``."""
        qkv = self.qkv(x)
        if self.runs_fused:
            return self._fused(qkv)
        return self._unfused(qkv, rope)

    def _fused(self, qkv: Tensor) -> Tensor:
        return surge_ops.na2d_qknorm_rope(
            qkv, self.q_norm.weight, self.q_norm.bias, self.k_norm.weight, self.k_norm.bias,
            heads=self.num_heads, kernel_size=self.kernel_size, dilation=self.dilation,
            eps=self.q_norm.eps, rope=self.rope_temperature is not None, scale=self.scale,
            backend=self.execution.attention_backend,
        )

    def _unfused(self, qkv: Tensor, rope: tuple[Tensor, Tensor] | None) -> Tensor:
        b, h, w, _ = qkv.shape
        q, k, v = qkv.reshape(b, h, w, 3, self.num_heads, self.head_dim).unbind(3)
        q = self.q_norm(q).to(v.dtype)
        k = self.k_norm(k).to(v.dtype)
        if self.rope_temperature is not None:
            sin, cos = rope if rope is not None else rope_tables(h, w, self.head_dim, self.rope_temperature, qkv.device)
            q, k = apply_rope(q, sin, cos), apply_rope(k, sin, cos)
        execution = self.execution
        out = surge_ops.na2d(q, k, v, self.kernel_size, dilation=self.dilation, scale=self.scale,
                             backend=execution.attention_backend,
                             torch_compile=execution.natten_torch_compile and q.dtype in (torch.float16, torch.bfloat16))
        return out.reshape(b, h, w, self.embed_dim)

    def extra_repr(self) -> str:
        return f"heads={self.num_heads}, kernel_size={self.kernel_size}, dilation={self.dilation}"


class NADBlock(nn.Module):
    """``x + ls1(attn(norm1(x)))`` then ``x + ls2(mlp(norm2(x)))``; norms and LayerScales are Identity by default."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        qk_norm: bool = False,
        proj_drop: float = 0.0,
        init_values: float | None = None,
        act_layer: str | Callable[[], nn.Module] = "relu",
        norm_layer: str | None = None,
        kernel_size: int | tuple[int, int] = 9,
        dilation: int | tuple[int, int] = 1,
        rope_temperature: float | None = None,
    ):
        super().__init__()
        self.norm1 = make_norm_layer(norm_layer, dim)
        self.attn = NeighborhoodAttention2d(
            dim, num_heads=num_heads, kernel_size=kernel_size, dilation=dilation, qkv_bias=qkv_bias,
            qk_norm=qk_norm, proj_drop=proj_drop, rope_temperature=rope_temperature,
        )
        self.ls1 = LayerScale(dim, init_values) if init_values is not None else nn.Identity()
        self.norm2 = make_norm_layer(norm_layer, dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(weight_casts.Linear(dim, hidden), make_activation(act_layer), weight_casts.Linear(hidden, dim))
        self.ls2 = LayerScale(dim, init_values) if init_values is not None else nn.Identity()
        self.execution = NADExecution()

    def set_execution(self, execution: NADExecution) -> "NADBlock":
        """How this block runs (:class:`NADExecution`; a NAD sets one for all its blocks)."""
        if not isinstance(execution, NADExecution):
            raise check.InvalidType("execution", "must be a NADExecution", execution)
        self.execution = execution
        self.attn.execution = execution
        return self

    # read-only views of the setting
    fused_block = property(lambda self: self.execution.fused_block)
    fused_block_max_width = property(lambda self: self.execution.block_max_width)
    fused_tail = property(lambda self: self.execution.fused_tail)

    # These checks run on every forward (twice a block: the stage asks whether its RoPE tables are
    # read), so they read submodules and parameters from their dicts: Module.__getattr__ costs about
    # a microsecond a name, which was ~40 names a block.
    @property
    def can_fuse_tail(self) -> bool:
        """``surge_ops.proj_residual_mlp`` computes proj, both residual sums and a ReLU MLP with biases:
        the released block, when it has no pre-norms, LayerScales or active dropout."""
        modules = self._modules
        identity = nn.Identity
        if not (isinstance(modules["norm1"], identity) and isinstance(modules["ls1"], identity)
                and isinstance(modules["norm2"], identity) and isinstance(modules["ls2"], identity)):
            return False
        attn = modules["attn"]._modules
        if self.training and attn["proj_drop"].p != 0:
            return False
        fc1, act, fc2 = modules["mlp"]._modules.values()
        return (type(act) is nn.ReLU and attn["proj"]._parameters["bias"] is not None
                and fc1._parameters["bias"] is not None and fc2._parameters["bias"] is not None)

    @property
    def can_fuse_block(self) -> bool:
        """``surge_ops.nad_block`` computes the released block: the fused tail's conditions, QK LayerNorm
        with the released RoPE temperature, and a qkv bias."""
        attn = self._modules["attn"]
        return self.can_fuse_tail and attn.can_fuse and attn._modules["qkv"]._parameters["bias"] is not None

    def block_weights(self) -> surge_ops.NADBlockWeights:
        """The block's parameters for ``surge_ops.nad_block``; at inference under autocast the four
        matrices are their cached casts (the op rounds them to the same values; biases and norms it
        reads in fp32)."""
        attn = self._modules["attn"]._modules
        fc1, _, fc2 = self._modules["mlp"]._modules.values()
        qkv, q_norm, k_norm, proj = (attn[name]._parameters for name in ("qkv", "q_norm", "k_norm", "proj"))
        fc1, fc2 = fc1._parameters, fc2._parameters
        cast = weight_casts.autocast_weight
        return surge_ops.NADBlockWeights(
            cast(qkv["weight"]), qkv["bias"], q_norm["weight"], q_norm["bias"], k_norm["weight"], k_norm["bias"],
            cast(proj["weight"]), proj["bias"], cast(fc1["weight"]), fc1["bias"], cast(fc2["weight"]), fc2["bias"],
        )

    def block_arguments(self) -> dict:
        """``surge_ops.nad_block``'s keyword arguments for this block (all but ``backend``)."""
        attn = self.attn
        return dict(heads=attn.num_heads, kernel_size=attn.kernel_size, dilation=attn.dilation, eps=attn.q_norm.eps,
                    rope=attn.rope_temperature is not None, scale=attn.scale)

    def set_fused_block(self, fused: bool | None = None, backend: str | None = None,
                        max_width: int | None = None) -> "NADBlock":
        """``NAD.set_fused_block`` for this block alone (None leaves a field as is)."""
        return self.set_execution(self.execution.changed(fused_block=fused, block_backend=backend,
                                                         block_max_width=max_width))

    def runs_fused_block(self, x: Tensor) -> bool:
        """Whether this call runs as one ``surge_ops.nad_block`` (:class:`NADExecution`'s rule)."""
        execution = self.execution
        if not execution.fused_block or self._modules["attn"].embed_dim > execution.block_max_width:
            return False
        return (execution.block_backend is not None or x.is_cuda) and self.can_fuse_block

    def reads_rope_tables(self, x: Tensor) -> bool:
        """Whether this call reads the stage's RoPE tables (only the unfused attention does)."""
        return not self._modules["attn"].runs_fused and not self.runs_fused_block(x)

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None) -> Tensor:
        execution = self.execution
        if self.runs_fused_block(x):
            return surge_ops.nad_block(x, self.block_weights(), backend=execution.block_backend,
                                       **self.block_arguments())
        if execution.fused_tail and self.can_fuse_tail:
            fc1, _, fc2 = self.mlp
            cast = weight_casts.autocast_weight
            return surge_ops.proj_residual_mlp(
                self.attn.attend(x, rope), x, cast(self.attn.proj.weight), self.attn.proj.bias, cast(fc1.weight),
                fc1.bias, cast(fc2.weight), fc2.bias, backend=execution.tail_backend,
            )
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.run_mlp(self.norm2(x)))

    def run_mlp(self, x: Tensor) -> Tensor:
        """``self.mlp(x)``; a ReLU MLP's first Linear and ReLU as one GEMM at inference (``linear_relu``)
        unless a forward hook watches them."""
        fc1, act, fc2 = self._modules["mlp"]._modules.values()
        if type(act) is nn.ReLU and not hooked(self.mlp, fc1, act):
            return fc2(linear_relu(fc1, x))
        return self.mlp(x)


class NADStage(nn.Module):
    def __init__(
        self,
        dim_in: int | None,
        dim_out: int | None,
        embed_dim: int,
        next_embed_dim: int | None,
        depth: int,
        head_dim: int,
        mlp_ratio: float,
        kernel_size: int | tuple[int, int],
        dilation: int | tuple[int, int],
        qk_norm: bool,
        rope: bool,
        rope_temperature_scale: float,
        init_values: float | None,
        input_init_values: float | None,
        norm_layer: str | None,
        act_layer: str | Callable[[], nn.Module],
        upsample_mode: str | None,
        upsample_refine_kernel_size: int | None,
        upsample_refine_padding_mode: str | None,
    ):
        super().__init__()
        self.head_dim = head_dim  # NAD checked that it divides embed_dim (and by 4 with RoPE)
        self.rope_temperature = effective_rope_temperature(kernel_size, dilation, rope_temperature_scale) if rope else None
        self.input_projection = weight_casts.Linear(dim_in, embed_dim) if dim_in is not None else nn.Identity()
        self.input_scale = LayerScale(embed_dim, input_init_values) if input_init_values is not None else nn.Identity()
        self.blocks = nn.Sequential(*(
            NADBlock(
                embed_dim, num_heads=embed_dim // head_dim, mlp_ratio=mlp_ratio, qk_norm=qk_norm,
                init_values=init_values, act_layer=act_layer, norm_layer=norm_layer,
                kernel_size=kernel_size, dilation=dilation, rope_temperature=self.rope_temperature,
            )
            for _ in range(depth)
        ))
        self.output_projection = weight_casts.Linear(embed_dim, dim_out) if dim_out is not None else None
        self.grad_checkpointing = False
        self.upsample = (
            UpsampleBlock(
                embed_dim, next_embed_dim, mode=upsample_mode, scale_factor=2,
                refine_kernel_size=upsample_refine_kernel_size, refine_padding_mode=upsample_refine_padding_mode,
            )
            if upsample_mode is not None and next_embed_dim is not None
            else None
        )

    def _rope_tables(self, x: Tensor) -> tuple[Tensor, Tensor] | None:
        # Only the unfused attention reads the tables; one pair serves every block of the stage.
        if self.rope_temperature is None or not any(b.reads_rope_tables(x) for b in self.blocks):
            return None
        return rope_tables(x.shape[1], x.shape[2], self.head_dim, self.rope_temperature, x.device)

    def forward(self, feature: Tensor | None, x: Tensor | None) -> tuple[Tensor | None, Tensor]:
        if feature is not None:
            feature = self.input_scale(self.input_projection(feature))
            x = feature if x is None else x + feature
            del feature  # not held while the blocks run: one activation less at the eager peak
        if x is None:
            raise ValueError("the first NAD stage needs an input feature")
        rope = self._rope_tables(x)
        for block in self.blocks:
            x = run_block(block, x, rope, checkpointed=self.grad_checkpointing)
        output = self.output_projection(x) if self.output_projection is not None else None
        if self.upsample is not None:
            x = self.upsample(x)
        return output, x


def kernel_pair(name: str, value) -> tuple[int, int]:
    """A window: an int or a per-axis pair, each >= 2."""
    kernel = pair(value, name, int)
    if min(kernel) < 2:
        raise check.InvalidValue(name, "must be >= 2 on every axis", value)
    return kernel


def dilation_pair(name: str, value) -> tuple[int, int]:
    dilation = pair(value, name, int)
    if min(dilation) < 1:
        raise check.InvalidValue(name, "must be >= 1 on every axis", value)
    return dilation


def optional_number(name: str, value) -> float | None:
    return check.optional(check.real, name, value)


def check_heads(embed_dim, head_dim, rope: bool) -> None:
    for i, (width, dim) in enumerate(zip(embed_dim, head_dim)):
        if width % dim:
            raise check.InvalidValue(f"head_dim[{i}]", f"must divide embed_dim[{i}] = {width}", dim)
        if rope and dim % 4:
            raise check.InvalidValue(f"head_dim[{i}]", "must be divisible by 4 for 2-D RoPE (or rope=False)", dim)


class NAD(StagedDecoder):
    """The decoder. ``dim_in[l]`` / ``dim_out[l]``: channels of stage l's input feature / output
    projection (None: none). SurGe uses ``dim_in=[1026, 2, 2, 2, 2]`` (encoder features + UV, then UV
    only) and ``dim_out=[None, None, None, None, 3]``. Per-stage arguments take a value or a list.

    ``fused_block`` runs each block as one ``surge_ops.nad_block`` call on a GPU; with it off,
    ``fused_attention`` / ``attention_backend`` choose the attention implementation and
    ``fused_block_tail`` whether each block's proj + MLP + residuals run as one op. They start the
    decoder's :class:`NADExecution` (:attr:`execution`, set at once with :meth:`set_execution`).
    Runtime choices, not part of the checkpoint.
    """

    def __init__(
        self,
        dim_in: Sequence[int | None],
        dim_out: Sequence[int | None],
        embed_dim: Sequence[int] = (1024, 512, 256, 128, 64),
        depth: int | Sequence[int] = 3,
        head_dim: int | Sequence[int] = 64,
        mlp_ratio: float = 4.0,
        kernel_size: int | Sequence = 9,
        dilation: int | Sequence = 1,
        qk_norm: bool | Sequence[bool] = True,
        rope: bool = True,
        rope_temperature_scale: float = DEFAULT_ROPE_TEMPERATURE_SCALE,
        init_values: float | None | Sequence = None,
        input_init_values: float | None | Sequence = None,
        norm_layer: str | None = None,
        act_layer: str | Callable[[], nn.Module] = "relu",
        upsample_mode: str | Sequence[str] = "conv_transpose",
        upsample_refine_kernel_size: int | None | Sequence = 3,
        upsample_refine_padding_mode: str | Sequence[str] = "zeros",
        fused_attention: bool = True,
        attention_backend: str | None = None,
        fused_block_tail: bool = False,
        fused_block: bool = True,
    ):
        super().__init__()
        dim_in, dim_out, embed_dim = check_decoder_widths(dim_in, dim_out, embed_dim)
        n = len(embed_dim)
        per = {
            "dim_in": dim_in, "dim_out": dim_out,
            "depth": per_stage("depth", depth, n, check.at_least(0)),
            "head_dim": per_stage("head_dim", head_dim, n, check.at_least(1)),
            "kernel_size": per_stage("kernel_size", kernel_size, n, kernel_pair),
            "dilation": per_stage("dilation", dilation, n, dilation_pair),
            "qk_norm": per_stage("qk_norm", qk_norm, n, check.boolean),
            "init_values": per_stage("init_values", init_values, n, optional_number),
            "input_init_values": per_stage("input_init_values", input_init_values, n, optional_number),
        }
        rope = check.boolean("rope", rope)
        check_heads(embed_dim, per["head_dim"], rope)
        mlp_ratio = check.positive("mlp_ratio", mlp_ratio)
        if min(int(width * mlp_ratio) for width in embed_dim) < 1:
            raise check.InvalidValue("mlp_ratio", "must give every stage an MLP of >= 1 channel (int(width * ratio))",
                                     mlp_ratio)
        rope_temperature_scale = check.positive("rope_temperature_scale", rope_temperature_scale)
        norm_layer = check.choice("norm_layer", norm_layer, NORM_LAYERS)
        if not callable(act_layer):
            check.choice("act_layer", act_layer, ACTIVATIONS)
        between = check_upsampling(n, upsample_mode, upsample_refine_kernel_size, upsample_refine_padding_mode)
        fused_attention = check.boolean("fused_attention", fused_attention)
        attention_backend = check.optional(check.string, "attention_backend", attention_backend)
        fused_block_tail = check.boolean("fused_block_tail", fused_block_tail)
        fused_block = check.boolean("fused_block", fused_block)
        self.stages = nn.ModuleList(
            NADStage(
                embed_dim=embed_dim[i], next_embed_dim=embed_dim[i + 1] if i + 1 < n else None,
                mlp_ratio=mlp_ratio, rope=rope, rope_temperature_scale=rope_temperature_scale,
                norm_layer=norm_layer, act_layer=act_layer,
                **{name: values[i] for name, values in per.items()},
                **{name: values[i] for name, values in between.items()},
            )
            for i in range(n)
        )
        self.set_execution(NADExecution(fused_block=fused_block, fused_attention=fused_attention,
                                        attention_backend=attention_backend, fused_tail=fused_block_tail))

    def attention_modules(self) -> list[NeighborhoodAttention2d]:
        return [m for m in self.modules() if isinstance(m, NeighborhoodAttention2d)]

    def blocks(self) -> list[NADBlock]:
        return [m for m in self.modules() if isinstance(m, NADBlock)]

    @property
    def execution(self) -> NADExecution:
        """How the blocks run (:class:`NADExecution`); change it with :meth:`set_execution`."""
        return self._execution

    def set_execution(self, execution: NADExecution) -> "NAD":
        """Every block runs as ``execution`` says, from the next call on (e.g.
        ``nad.set_execution(dataclasses.replace(nad.execution, fused_block=False))``)."""
        if not isinstance(execution, NADExecution):
            raise check.InvalidType("execution", "must be a NADExecution", execution)
        for block in self.blocks():
            block.set_execution(execution)
        self._execution = execution
        return self

    # Thin wrappers over set_execution, each for a few fields; None leaves a field as it is (to give a
    # backend back to the automatic choice, set_execution(dataclasses.replace(nad.execution, ...=None))).

    def set_fused_block(self, fused: bool | None = None, backend: str | None = None,
                        max_width: int | None = None) -> "NAD":
        """:class:`NADExecution`'s ``fused_block``, ``block_backend`` and ``block_max_width``."""
        fused = check.optional(check.boolean, "fused", fused)
        backend = check.optional(check.string, "backend", backend)
        max_width = check.optional(check.integer_at_least, "max_width", max_width, 1)
        return self.set_execution(self.execution.changed(fused_block=fused, block_backend=backend,
                                                         block_max_width=max_width))

    def set_attention(self, fused: bool | None = None, backend: str | None = None) -> "NAD":
        """:class:`NADExecution`'s ``fused_attention`` and ``attention_backend`` (the per-op path's)."""
        fused = check.optional(check.boolean, "fused", fused)
        backend = check.optional(check.string, "backend", backend)
        return self.set_execution(self.execution.changed(fused_attention=fused, attention_backend=backend))

    def set_block_tail(self, fused: bool | None = None, backend: str | None = None) -> "NAD":
        """:class:`NADExecution`'s ``fused_tail`` and ``tail_backend`` (the per-op path's)."""
        fused = check.optional(check.boolean, "fused", fused)
        backend = check.optional(check.string, "backend", backend)
        return self.set_execution(self.execution.changed(fused_tail=fused, tail_backend=backend))
