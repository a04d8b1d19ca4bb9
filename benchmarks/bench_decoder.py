"""NAD against ConvStack-L: latency, peak memory, FLOPs and the quality cost of each precision policy.

The paper's protocol (appendix "Decoder Runtime Tradeoff"): 512 x 512, batch 1, median over 50 timed
iterations after 10 warm-ups, device-synchronised, ``torch.compile(dynamic=True)``, peak memory from
``torch.cuda.max_memory_allocated``. This script runs that table and the matrix around it:

* modes: ``decoder`` (the decoder alone, on random encoder-like features at the token grid),
  ``model`` (encoder + decoder on an image; the encoder always runs under bf16 autocast, the paper's
  setting, and the policy applies to the decoder) and ``train`` (one decoder training step:
  forward + backward + AdamW; ``--grad-checkpointing`` adds the same step with every block recomputed
  in the backward, for both decoders).
* precision policies: ``fp32-strict`` (no TF32 anywhere), ``fp32`` (torch defaults: cuDNN TF32 on,
  matmul TF32 off -- the paper's decoder setting), ``tf32`` (both on), ``bf16`` (autocast).
* NAD attention backends: ``cuda`` / ``triton`` / ``triton-tma`` / ``torch`` (any backend the op
  registers) run the fused ``na2d_qknorm_rope`` op with that backend; ``natten`` runs the unfused chain
  the released model runs (LayerNorm + RoPE + ``natten.na2d``); ``unfused-<backend>`` runs that chain on
  ``surge_ops.na2d`` with <backend>; a ``+tail`` suffix also fuses every block's proj + MLP.
  Backends that cannot run here are listed with their reason instead of a time.
* sizes: the output side in pixels. The decoder's output is 16x its token grid, so a size S runs the
  decoder on an (S/16) x (S/16) grid (32 x 32 at 512, as the paper's FLOP count); a ``model`` row
  asks the model for (S/16)^2 tokens, so its decoder does the same work as the ``decoder`` row.

Every row reports the median time, achieved TFLOP/s and time / floor, where the floor is the larger of
FLOPs over the measured matmul rate of the policy's arithmetic (convolutions and matmuls separately:
``fp32`` runs convolutions on TF32 and Linear layers in fp32) and parameters + inputs + outputs over
the measured copy bandwidth. FLOPs come from ``torch.utils.flop_counter.FlopCounterMode`` on the meta
device plus 4 N k^2 D heads per attention block (14 N k^2 D heads for forward + backward), since the
attention is a custom op the counter cannot see.

Compilation: each configuration's first call compiles; when that fails the row runs eager and says
why. ``--compile auto`` (the default) compiles the paper's rows (512 px, batch 1, inference) while a
compile-time budget lasts and runs the rest eager; ``all`` compiles every inference row; ``none``
compiles nothing. Each row records whether it ran compiled. Slow rows time fewer iterations
(``--row-budget-s``) and record how many.

Examples:
  python benchmarks/bench_decoder.py --quick                       # 512 px, batch 1, < 5 min on an H100
  python benchmarks/bench_decoder.py                               # the full matrix
  python benchmarks/bench_decoder.py --quick --profile             # + top CUDA kernels of each decoder
  python benchmarks/bench_decoder.py --policies bf16 fp32 --sizes 512 1024 --backends cuda natten
  python benchmarks/bench_decoder.py --device cpu --quick --sizes 64     # tiny widths on the CPU
  python benchmarks/bench_decoder.py --compile all --compile-mode reduce-overhead --no-train --profile
  python benchmarks/bench_decoder.py --quick --grad-checkpointing  # training peak with recomputed blocks
  python benchmarks/bench_decoder.py --quick --weights runs/surge/checkpoints/step_0120000/model  # trained
  python benchmarks/bench_decoder.py --plots-only benchmarks/results/decoder_<card>_<date>.json
  python benchmarks/bench_decoder.py --merge benchmarks/results/decoder_a_<card>_<date>.json decoder_b_...json

Quality: each policy's points against fp32-strict's (relative L2, MAE_normal) on synthetic scenes.
Without ``--weights`` the decoders have random weights: the relative L2 is meaningful, the normals
of a random point map are not.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import gc
import json
import math
import pathlib
import sys
import time
import traceback
import warnings
from typing import Callable, Sequence

import torch
from torch import Tensor, nn

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import surge_ops  # noqa: E402
from surge_ops import _launch  # noqa: E402
from benchmarks import harness, plots  # noqa: E402
from surge.inference.graphs import GraphCache, capture_cuda_graph, capture_eagerly  # noqa: E402
from surge.train.captured_step import CapturedStep  # noqa: E402
from surge.inference.precision import DECODER_PRECISIONS, DecoderPrecision  # noqa: E402
from surge.models import gemm_grads, weight_casts  # noqa: E402

NAME = "decoder"

# ---------------------------------------------------------------------------------------------
# precision policies
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Policy(DecoderPrecision):
    """A decoder precision policy (``surge.inference.precision``, the one ``SurGe.infer`` runs) with
    what the benchmark asks of it."""

    def rate_key(self, kind: str) -> tuple[torch.dtype, bool]:
        """(dtype, tf32) of the arithmetic that ``kind`` ("matmul", "conv", "attention") runs in."""
        if self.autocast is not None:
            return self.autocast, False
        tf32 = self.cudnn_tf32 if kind == "conv" else self.matmul_tf32
        return torch.float32, tf32

    def flags(self):
        """The policy's TF32 flags for the block (the benchmark runs on CUDA, or on a CPU where they do nothing)."""
        return self._tf32_flags(torch.device("cuda"))

    def autocast_scope(self, device: torch.device, cache: bool = True):
        """``cache=False`` for CUDA graphs: a weight cast cached across the autocast region would be freed
        at its end while a captured graph still reads it (``SurGe.infer`` runs the same way)."""
        if self.autocast is None:
            return contextlib.nullcontext()
        return torch.autocast(device.type, dtype=self.autocast, cache_enabled=cache)


POLICIES = {name: Policy(**dataclasses.asdict(policy)) for name, policy in DECODER_PRECISIONS.items()}
PAPER_POLICY = "fp32"  # the paper times its decoders in fp32 under torch defaults

# ---------------------------------------------------------------------------------------------
# model sizes
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Scale:
    widths: tuple[int, ...]
    depth: int
    head_dim: int
    kernel_size: int
    encoders: dict  # encoder name -> DINOv2 architecture name (or a dict of ViT sizes)


SCALES = {
    "paper": Scale(widths=(1024, 512, 256, 128, 64), depth=3, head_dim=64, kernel_size=9,
                   encoders={"dinov2-l": "vitl14", "dinov2-g": "vitg14"}),
    # Small enough for a CPU at 64 px: grid 4 x 4, kernel 3, two heads on the first stage.
    "tiny": Scale(widths=(32, 16, 16, 16, 16), depth=1, head_dim=16, kernel_size=3,
                  encoders={"dinov2-l": dict(embed_dim=64, depth=4, num_heads=2),
                            "dinov2-g": dict(embed_dim=96, depth=4, num_heads=2)}),
}
UPSAMPLING = 16  # decoder output side / token grid side (four 2x stages)

DECODERS = ("nad", "convstack-l")
DECODER_LABEL = {"nad": "NAD", "convstack-l": "ConvStack-L"}
ENCODERS = ("none", "dinov2-l", "dinov2-g")
ENCODER_LABEL = {"none": "None", "dinov2-l": "DINOv2-L", "dinov2-g": "DINOv2-g"}
# "<backend>+tail": that attention, and every NAD block ending in the fused proj_residual_mlp op
TAIL_SUFFIX = "+tail"
# the CUDA fused core with a LayerNorm + RoPE row pass (over q and k, or k only) before its forward
# each NAD block one surge_ops.nad_block call (the model's default on a GPU): the whole block in one
# kernel up to its width, the split ops (cuBLAS qkv, fused core, fused tail) beyond
BLOCK_BACKEND = "block"
BACKENDS = (BLOCK_BACKEND, "cuda", "cuda" + TAIL_SUFFIX, "triton", "natten", "torch")
NO_BACKEND = "-"  # ConvStack-L has no attention

# The paper's Table (H100, ms, GiB); decoders in fp32, encoders under bf16 autocast.
PAPER_TABLE = {
    ("dinov2-g", "convstack-l"): (20.89, 5.02), ("dinov2-g", "nad"): (27.15, 5.23),
    ("dinov2-l", "convstack-l"): (14.53, 1.87), ("dinov2-l", "nad"): (21.15, 2.02),
    ("none", "convstack-l"): (5.94, 0.72), ("none", "nad"): (13.56, 0.88),
}

# ---------------------------------------------------------------------------------------------
# attention backends of the NAD
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Attention:
    """How the NAD computes attention: the fused op or the unfused chain, on a surge_ops backend."""

    fused: bool
    backend: str | None  # None: the op's automatic choice
    tail: bool = False  # each block's proj + MLP + residuals as one surge_ops.proj_residual_mlp
    block: bool = False  # each block one surge_ops.nad_block call (backend=None); the rest is then unused
    block_max_width: int | None = None  # the widest block that runs fused (None: the model's default)

    @classmethod
    def parse(cls, name: str) -> "Attention":
        if name == BLOCK_BACKEND or name.startswith(BLOCK_BACKEND + "-"):  # "block-256": fused up to 256 channels
            width = name.removeprefix(BLOCK_BACKEND).removeprefix("-")
            if name != BLOCK_BACKEND and not (width.isdigit() and int(width) > 0):
                raise ValueError(f"backend {name!r}: the fused blocks' width after '{BLOCK_BACKEND}-' must be an "
                                 "int >= 1, e.g. block-256")
            # the other blocks on the model's automatic choice, as SurGe runs them (CUDA eager, the TMA
            # main loop inside a capture)
            return cls(fused=True, backend=None, block=True, block_max_width=int(width) if width else None)
        base, tail = name.removesuffix(TAIL_SUFFIX), name.endswith(TAIL_SUFFIX)
        if base == "natten":
            return cls(fused=False, backend="natten", tail=tail)  # natten has no fused QK-norm + RoPE
        if base.startswith("unfused-"):
            return cls(fused=False, backend=base.removeprefix("unfused-"), tail=tail)
        return cls(fused=True, backend=base, tail=tail)

    def execution(self):
        """The NAD's :class:`~surge.models.nad.NADExecution` for this row: every field set (backends the
        row does not name: automatic; natten's compiled flex attention where natten allows it here)."""
        from surge.models.nad import FUSED_BLOCK_MAX_WIDTH, NADExecution

        return NADExecution(fused_block=self.block, block_max_width=self.block_max_width or FUSED_BLOCK_MAX_WIDTH,
                            fused_attention=self.fused, attention_backend=self.backend, fused_tail=self.tail,
                            natten_torch_compile=self.backend == "natten" and harness.natten_flex_compiles())

    def unavailable(self) -> str | None:
        if self.block:
            return surge_ops.backends()["nad_block"]["split"]
        op = "na2d_qknorm_rope" if self.fused else "na2d"
        table = surge_ops.backends().get(op, {})
        if self.backend not in table:
            built = ", ".join(table) or "none"
            return f"surge_ops.{op} has no {self.backend!r} backend in this build (registered: {built})"
        return table[self.backend]


def natten_note() -> str:
    try:
        import natten
    except ImportError:
        return "natten not installed"
    if getattr(natten, "HAS_LIBNATTEN", False):
        return f"natten {natten.__version__} with its compiled library"
    how = "compiled (torch_compile=True) for 16-bit inputs, eager for fp32" if harness.natten_flex_compiles() \
        else "eager"
    return f"natten {natten.__version__} without its compiled library (flex attention backend, {how})"


# ---------------------------------------------------------------------------------------------
# models (the only place that knows the model constructors)
# ---------------------------------------------------------------------------------------------


_DECODER_TYPES = {"nad": "NAD", "convstack-l": "ConvStackL"}


def model_config(encoder: str, decoder: str, scale: Scale) -> dict:
    """``SurGe.from_config``'s dict: the scale's widths, the encoder under bf16 autocast (the paper's)."""
    from surge.models.configs import surge_config

    options = dict(head_dim=scale.head_dim, kernel_size=scale.kernel_size) if decoder == "nad" else {}
    backbone = scale.encoders.get(encoder, scale.encoders["dinov2-l"])
    backbone = f"dinov2_{backbone}" if isinstance(backbone, str) else backbone
    config = surge_config(backbone=backbone, decoder=_DECODER_TYPES[decoder], widths=scale.widths,
                          depth=scale.depth, **options)
    config["encoder"]["autocast_dtype"] = "bfloat16"
    return config


def build_decoder(decoder: str, scale: Scale) -> nn.Module:
    """NAD or ConvStack-L exactly as SurGe builds its head: stage 1 gets features + UV, stages 2-5 UV."""
    from surge.models.surge import build_module

    return build_module(model_config("dinov2-l", decoder, scale)["points_head"])


def build_encoder(encoder: str, scale: Scale) -> nn.Module:
    """DINOv2 with random weights, its last 4 layers projected to the decoder's width, bf16 autocast."""
    from surge.models.surge import build_module

    return build_module(model_config(encoder, "convstack-l", scale)["encoder"])


def set_attention(model: nn.Module, attention: Attention | None) -> None:
    """The NAD's runtime choice of attention and block tail, on a decoder or on a ``Head`` /
    ``FullModel`` around one (a no-op for ConvStack-L)."""
    decoder = getattr(model, "decoder", model)
    if attention is not None and hasattr(decoder, "set_execution"):
        decoder.set_execution(attention.execution())



def decoder_inputs(batch: int, grid: int, scale: Scale, device) -> list[Tensor]:
    """Channels-last decoder inputs as SurGe makes them: random encoder-like features + UV, then UV."""
    from surge.geometry import normalized_view_plane_uv

    uv = [normalized_view_plane_uv(grid * 2**level, grid * 2**level, 1.0, torch.float32, device)
          .expand(batch, -1, -1, -1).contiguous() for level in range(len(scale.widths))]
    encoder_like = torch.randn(batch, grid, grid, scale.widths[0], device=device)
    return [torch.cat([encoder_like, uv[0]], dim=-1), *uv[1:]]


def run_decoder(decoder: nn.Module, features: Sequence[Tensor]) -> Tensor:
    """The last stage's raw (xi, eta, rho) map, channels-last, as SurGe calls its head."""
    return decoder.forward_channels_last(features)[-1]


class Head(nn.Module):
    """The decoder alone as one module whose ``forward`` is what SurGe runs (what torch.compile wraps)."""

    def __init__(self, decoder: nn.Module):
        super().__init__()
        self.decoder = decoder

    def forward(self, features: list[Tensor]) -> Tensor:
        return run_decoder(self.decoder, features)


def remap_points(raw: Tensor) -> Tensor:
    """(xi, eta, rho) -> (xi e^rho, eta e^rho, e^rho), channels-last, in fp32 (SurGe's remap_output="exp")."""
    xy, rho = raw.float().split([2, 1], dim=-1)
    z = rho.exp()
    return torch.cat([xy * z, z], dim=-1)


class FullModel(nn.Module):
    """A SurGe model whose decoder may run under the caller's autocast.

    ``SurGe.forward`` pins its decoder to fp32, the released behaviour; with ``decoder_autocast`` off
    this calls it unchanged. With it on (the bf16 policy) it runs the same steps -- SurGe's
    ``decoder_features``, its head, the bilinear resize and the remap -- without the pin.
    """

    def __init__(self, surge: nn.Module):
        super().__init__()
        self.surge = surge
        self.decoder_autocast = False

    @property
    def decoder(self) -> nn.Module:
        return self.surge.points_head

    def forward(self, image: Tensor, num_tokens: int) -> Tensor:
        if not self.decoder_autocast:
            return self.surge(image, num_tokens)["points"]
        height, width = image.shape[-2:]
        raw = run_decoder(self.surge.points_head, self.surge.decoder_features(image, num_tokens))
        raw = torch.nn.functional.interpolate(raw.permute(0, 3, 1, 2), (height, width), mode="bilinear",
                                              align_corners=False).permute(0, 2, 3, 1)
        return self.surge._remap_points(raw.float())


def build_full_model(encoder: str, decoder: str, scale: Scale, shared_encoder: nn.Module | None = None) -> FullModel:
    from surge.models.surge import SurGe

    surge = SurGe.from_config(model_config(encoder, decoder, scale))
    if shared_encoder is not None:
        surge.encoder = shared_encoder  # one DINOv2 serves every decoder of a run
    return FullModel(surge)


# ---------------------------------------------------------------------------------------------
# FLOPs and bytes
# ---------------------------------------------------------------------------------------------


def attention_flop_hooks(model: nn.Module, per_block: dict, train: bool):
    """Forward hooks adding the neighborhood attention's FLOPs (4 N k^2 D heads, x3.5 with backward)."""
    factor = 14 if train else 4
    handles = []
    for module in model.modules():
        if type(module).__name__ != "NeighborhoodAttention2d":
            continue

        def hook(mod, args, _output, factor=factor):
            b, x, y, _ = args[0].shape
            kx, ky = mod.kernel_size
            per_block["attention"] = per_block.get("attention", 0) + factor * b * x * y * kx * ky * mod.head_dim * mod.num_heads

        handles.append(module.register_forward_hook(hook))
    return handles


def flop_split(counts: dict) -> dict[str, int]:
    split = {"matmul": 0, "conv": 0}
    for op, flops in counts.items():
        split["conv" if "convolution" in str(op) else "matmul"] += int(flops)
    return split


@functools.lru_cache(maxsize=None)
def count_work(case: "Case", scale_name: str) -> dict:
    """FLOPs by kind (matmul, conv, attention; encoder separately) and bytes, on the meta device."""
    from torch.utils.flop_counter import FlopCounterMode

    scale = SCALES[scale_name]
    grid = case.size // UPSAMPLING
    with torch.device("meta"):
        torch.manual_seed(0)
        workload = make_workload(case, scale, torch.device("meta"))
    for module in workload.module.modules():
        if getattr(module, "autocast_dtype", None) is not None:
            module.autocast_dtype = None  # autocast has no meta device; FLOPs do not depend on the dtype
    if isinstance(workload.module, FullModel):
        workload.module.decoder_autocast = True  # the same steps without SurGe.forward's autocast pin
    counter = FlopCounterMode(display=False)
    attention: dict = {}
    handles = attention_flop_hooks(workload.module, attention, case.mode == "train")
    try:
        with counter, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            workload.once()
    finally:
        for h in handles:
            h.remove()
    counts = counter.get_flop_counts()
    total = flop_split(counts.get("Global", {}))
    encoder_names = sorted((name for name in counts if name.endswith(".encoder")), key=lambda name: name.count("."))
    encoder = flop_split(counts[encoder_names[0]]) if encoder_names else {"matmul": 0, "conv": 0}
    work = {
        "matmul": total["matmul"] - encoder["matmul"], "conv": total["conv"] - encoder["conv"],
        "attention": attention.get("attention", 0), "encoder": encoder["matmul"] + encoder["conv"],
        "bytes": workload.bytes_once, "grid": grid,
    }
    work["total"] = work["matmul"] + work["conv"] + work["attention"] + work["encoder"]
    return work


def floor_ms(work: dict, policy: Policy, device: str) -> float:
    """max(FLOPs / the policy's matmul rate per kind, bytes once / copy bandwidth)."""
    compute = 0.0
    for kind in ("matmul", "conv", "attention"):
        if work[kind]:
            dtype, tf32 = policy.rate_key(kind)
            compute += work[kind] / (harness.matmul_tflops(dtype, tf32, device) * 1e12)
    if work["encoder"]:
        compute += work["encoder"] / (harness.matmul_tflops(torch.bfloat16, False, device) * 1e12)
    memory = work["bytes"] / (harness.copy_bandwidth_gbs(device) * 1e9)
    return max(compute, memory) * 1e3


# ---------------------------------------------------------------------------------------------
# workloads: one call of the thing a row times
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Case:
    mode: str  # "decoder", "model" or "train"
    encoder: str
    decoder: str
    backend: str
    policy: str
    size: int
    batch: int
    grad_checkpointing: bool = False  # training rows: the decoder's blocks recompute in the backward

    @property
    def paper_row(self) -> bool:
        return self.size == 512 and self.batch == 1

    def key(self) -> dict:
        key = dataclasses.asdict(self)
        if not self.grad_checkpointing:  # only the rows that use it carry it
            del key["grad_checkpointing"]
        return key


@dataclasses.dataclass
class Workload:
    module: nn.Module  # what torch.compile wraps
    once: Callable[[], object]  # one timed call (eager)
    bytes_once: float
    make_call: Callable[[Callable], Callable[[], object]]  # module-like callable -> timed call
    # Bytes this row's model holds between calls (weights, inputs, optimizer state): the base of its
    # peak memory. Not torch.cuda.memory_allocated(), which also counts the other cached models.
    resident_bytes: Callable[[], int]
    # train rows: the whole step (forward, loss, backward, AdamW) captured into a CUDA graph
    captured_step: "Callable[[], CapturedStep] | None" = None


def parameter_bytes(module: nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in module.parameters())


def tensor_bytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors if isinstance(t, Tensor))


def make_workload(case: Case, scale: Scale, device: torch.device, models: "ModelCache | None" = None) -> Workload:
    builders = {"decoder": decoder_workload, "model": model_workload, "train": train_workload}
    return builders[case.mode](case, scale, device, models)


def _cached(models, key, build):
    return models.get(key, build) if models is not None else build()


def _decoder(case: Case, scale: Scale, device, models) -> nn.Module:
    def build():
        torch.manual_seed(0)
        with torch.device(device):
            return Head(build_decoder(case.decoder, scale))

    model = _cached(models, ("none", case.mode, case.decoder, case.backend), build)
    set_attention(model, None if case.backend == NO_BACKEND else Attention.parse(case.backend))
    return model


def decoder_workload(case: Case, scale: Scale, device, models) -> Workload:
    model = _decoder(case, scale, device, models).eval()
    inputs = decoder_inputs(case.batch, case.size // UPSAMPLING, scale, device)

    def make_call(fn):
        return lambda: fn(inputs)

    out_bytes = case.batch * 3 * case.size**2 * 4
    resident = parameter_bytes(model) + tensor_bytes(inputs)
    return Workload(model, make_call(model), resident + out_bytes, make_call, lambda: resident)


def model_workload(case: Case, scale: Scale, device, models) -> Workload:
    def build_shared_encoder():
        torch.manual_seed(0)
        with torch.device(device):
            return build_encoder(case.encoder, scale)

    def build():
        encoder = _cached(models, (case.encoder, "encoder"), build_shared_encoder)
        torch.manual_seed(0)
        with torch.device(device):
            return build_full_model(case.encoder, case.decoder, scale, encoder)

    model = _cached(models, (case.encoder, "model", case.decoder, case.backend), build).eval()
    model.decoder_autocast = POLICIES[case.policy].autocast is not None
    set_attention(model, None if case.backend == NO_BACKEND else Attention.parse(case.backend))
    image = torch.rand(case.batch, 3, case.size, case.size, device=device)
    num_tokens = (case.size // UPSAMPLING) ** 2

    def make_call(fn):
        return lambda: fn(image, num_tokens)

    out_bytes = case.batch * 3 * case.size**2 * 4
    resident = parameter_bytes(model) + tensor_bytes([image])
    return Workload(model, make_call(model), resident + out_bytes, make_call, lambda: resident)


ADAMW_FORMS = ("fused", "foreach")
_adamw = {"form": "fused"}  # --adamw


def adamw(parameters, device: torch.device, capturable: bool = False) -> torch.optim.AdamW:
    """The training rows' AdamW in ``--adamw``'s form on a GPU: fused (the trainer's there) or foreach;
    a CPU takes foreach, the meta device the per-tensor loop. ``capturable``: a captured step's."""
    options = {"fused": True} if _adamw["form"] == "fused" and device.type == "cuda" else {"foreach": device.type != "meta"}
    if capturable:
        options["capturable"] = device.type == "cuda"  # a CPU has no capture, and AdamW no capturable mode there
    return torch.optim.AdamW(parameters, lr=1e-4, **options)


def train_workload(case: Case, scale: Scale, device, models) -> Workload:
    model = _decoder(case, scale, device, models).train()
    model.decoder.set_grad_checkpointing(case.grad_checkpointing)  # the cached model serves both kinds of row
    inputs = decoder_inputs(case.batch, case.size // UPSAMPLING, scale, device)
    optimizer = adamw(model.parameters(), device)
    optimizers = [optimizer]  # the eager rows', then a captured row's own
    policy = POLICIES[case.policy]

    def make_step(fn, optimizer):
        def step(*features):
            with policy.autocast_scope(device):
                points = fn(list(features))
            loss = points.float().square().mean()
            loss.backward()
            if device.type != "meta":
                optimizer.step()
            # detached: a loss kept by the caller would keep the step's autograd graph, and with it the
            # parameters' AccumulateGrad nodes and their stream, alive into a later capture, which then fails
            return loss.detach()

        return step

    def make_call(fn):
        step = make_step(fn, optimizer)

        def zeroed_step():
            optimizer.zero_grad(set_to_none=True)
            return step(*inputs)

        return zeroed_step

    def captured_step() -> CapturedStep:
        # its own optimizer: capturable AdamW keeps its step count on the GPU (the eager rows' does not)
        capturable = adamw(model.parameters(), device, capturable=True)
        captured = CapturedStep(make_step(model, capturable), inputs, capturable)
        optimizer.state.clear()  # the eager rows' moments: not this row's memory
        optimizers.append(capturable)
        return captured

    # Parameters read forward and backward, gradients written and read, AdamW's moments read and written.
    def resident() -> int:  # AdamW's moments exist after the first step
        state = [t for o in optimizers for s in o.state.values() for t in s.values()]
        return parameter_bytes(model) + tensor_bytes(inputs) + tensor_bytes(state)

    return Workload(model, make_call(model), 7 * parameter_bytes(model) + 2 * tensor_bytes(inputs), make_call,
                    resident, captured_step)


class ModelCache:
    """Built models by (encoder, ...) key. The decoders alone stay; models of one encoder at a time
    (a DINOv2-g is 4.4 GB) share that encoder. Compiled wrappers live and die with their models."""

    def __init__(self, compiler: "Compiler | None" = None):
        self.models: dict = {}
        self.compiler = compiler

    def switch(self, encoder: str | None) -> None:
        """Keeps the decoder-only models and those of ``encoder`` (None: drops everything)."""
        keep = {"none", encoder} if encoder is not None else set()
        stale = [key for key in self.models if key[0] not in keep]
        for key in stale:
            if self.compiler is not None:
                self.compiler.forget(self.models[key])
            del self.models[key]
        if stale:
            gc.collect()
            if torch.cuda.is_available():
                torch.cuda.empty_cache()

    def get(self, key, build):
        if key not in self.models:
            self.models[key] = build()
        return self.models[key]


# ---------------------------------------------------------------------------------------------
# compile, time, measure
# ---------------------------------------------------------------------------------------------


CUDA_GRAPHS = "cuda-graphs"  # a --compile-mode that is not torch.compile's: capture the eager model, no Inductor
GRAPHS_DISPATCH_NOTE = {"device-time": "backends chosen by device time (surge_ops.device_time_only, as SurGe.infer)",
                        "eager": "backends chosen as for an eager call"}


def numerics_state(device: torch.device) -> tuple:
    """What a captured graph bakes in besides its inputs: autocast and the TF32 switches. One model
    serves every policy's rows, so each policy must get its own capture (torch.compile guards on the same)."""
    return (torch.is_autocast_enabled(device.type), torch.get_autocast_dtype(device.type),
            torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)


class GraphedModule:
    """``module`` captured into one CUDA graph per input signature and replayed, as ``SurGe.infer`` runs
    its decoder (``surge.inference.graphs``): the eager kernels without their per-launch host time, and
    without Inductor's compilation. Non-tensor arguments are part of the signature. On a CPU the same
    contract runs eagerly (``capture_eagerly``), which is what the CPU tests check."""

    def __init__(self, module: nn.Module, device: torch.device, device_time_only: bool = True):
        self.module, self.device = module, device
        capture = capture_cuda_graph if device.type == "cuda" else capture_eagerly
        self.cache = GraphCache(capture=capture, capacity=4, devices=(device.type,), device_time_only=device_time_only)

    def same_dispatch(self):
        """The backend choice the captures make (``surge_ops.device_time_only`` as their cache sets it), for
        an eager call that must run the same kernels (``replay_error``'s reference)."""
        return surge_ops.device_time_only(self.cache.device_time_only)

    def __call__(self, *args):
        leaves, spec = torch.utils._pytree.tree_flatten(args)
        tensor_at = [i for i, leaf in enumerate(leaves) if isinstance(leaf, Tensor)]
        constants = tuple((i, leaf) for i, leaf in enumerate(leaves) if i not in tensor_at)

        def forward(*tensors):
            filled = list(leaves)
            for i, tensor in zip(tensor_at, tensors, strict=True):
                filled[i] = tensor
            return self.module(*torch.utils._pytree.tree_unflatten(filled, spec))

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a failed capture is raised below instead
            out = self.cache.run(forward, [leaves[i] for i in tensor_at], (constants, numerics_state(self.device)))
        if self.cache.failures:  # the cache would go on eagerly; a row labelled "graphs" must not
            raise RuntimeError(f"CUDA graph capture failed: {next(iter(self.cache.failures.values()))}")
        if self.cache.eager_choice:  # nor may a row labelled device-time dispatch run the eager choice
            raise RuntimeError("CUDA graph capture with backends chosen by device time failed: "
                               f"{next(iter(self.cache.eager_choice.values()))}")
        return out


REPLAY_TOLERANCE = 1e-5  # a replay runs the eager kernels: far below tf32's 2e-4 or bf16's 4e-3 against fp32


def replay_error(eager: Callable[[], object], replay: Callable[[], object]) -> float:
    """The largest relative L2 distance between a replay's output tensors and the eager call's; raises
    when it is more than rounding, so that a row never times a graph that computes something else
    (another policy's capture, a stale input)."""
    want, _ = torch.utils._pytree.tree_flatten(eager())
    got, _ = torch.utils._pytree.tree_flatten(replay())
    pairs = [(g, w) for g, w in zip(got, want, strict=True) if isinstance(w, Tensor)]
    error = max(((g.double() - w.double()).norm() / w.double().norm().clamp_min(1e-30)).item() for g, w in pairs)
    if not error <= REPLAY_TOLERANCE:
        raise RuntimeError(f"the replay's output differs from the eager call's by {error:.2e} (relative L2), "
                           f"more than {REPLAY_TOLERANCE:g}")
    return error


UPDATE_TOLERANCE = 1e-2  # AdamW's first updates are about lr * sign(gradient): a gradient near 0 may flip one


def step_replay_error(step: CapturedStep) -> tuple[float, float]:
    """A captured training step against the same step run eagerly from the same state: the relative
    error of the loss and the relative L2 distance of the parameter updates. The state (parameters,
    AdamW's moments and step count) is put back after the eager step, so the replay starts where it
    did; raises when either is more than rounding."""
    state = step.state_tensors()
    before = [t.clone() for t in state]
    step.optimizer.zero_grad(set_to_none=True)
    want_loss = step.step(*step.static_inputs).detach().double()
    want = [p.detach().double() - b.double() for p, b in zip(step.parameters, before)]
    with torch.no_grad():
        for t, b in zip(state, before):
            t.copy_(b)
    got_loss = step(*step.static_inputs).detach().double()
    got = [p.detach().double() - b.double() for p, b in zip(step.parameters, before)]
    loss_error = ((got_loss - want_loss).abs() / want_loss.abs().clamp_min(1e-30)).item()
    want_flat, got_flat = torch.cat([w.flatten() for w in want]), torch.cat([g.flatten() for g in got])
    update_error = ((got_flat - want_flat).norm() / want_flat.norm().clamp_min(1e-30)).item()
    if not (loss_error <= REPLAY_TOLERANCE and update_error <= UPDATE_TOLERANCE):
        raise RuntimeError(f"the captured step differs from the eager step: loss by {loss_error:.2e} (at most "
                           f"{REPLAY_TOLERANCE:g}), parameter updates by {update_error:.2e} (at most {UPDATE_TOLERANCE:g})")
    return loss_error, update_error


class Compiler:
    """torch.compile(dynamic=True) per model (or, in the ``cuda-graphs`` mode, a CUDA graph capture of the
    eager model), within a budget of compile seconds; failures fall back."""

    def __init__(self, mode: str, budget_s: float, compile_mode: str = "default", graphs_dispatch: str = "device-time"):
        self.mode, self.budget_s, self.spent_s = mode, budget_s, 0.0
        self.compile_mode = compile_mode  # "reduce-overhead" adds CUDA graphs to Inductor; CUDA_GRAPHS has none
        self.graphs_dispatch = graphs_dispatch  # CUDA_GRAPHS: backends by device time (as SurGe.infer) or as eager
        self.compiled: dict[int, Callable] = {}
        self.failed: dict[int, str] = {}

    def reason_not_to(self, case: Case, module: nn.Module) -> str | None:
        if self.mode == "none":
            return "--compile none"
        if case.mode == "train" and self.compile_mode != CUDA_GRAPHS:
            return f"training rows run eager or, with --compile-mode {CUDA_GRAPHS}, captured whole"
        if self.mode == "auto" and not case.paper_row:
            return "--compile auto compiles the 512 px batch-1 rows only"
        if id(module) in self.failed:
            return self.failed[id(module)]
        if id(module) not in self.compiled and self.spent_s >= self.budget_s:
            return f"compile budget of {self.budget_s:.0f} s spent"
        return None

    def step_dispatch(self):
        """The backend choice a captured training step makes: by device time, or as an eager call."""
        return surge_ops.device_time_only(self.graphs_dispatch == "device-time")

    @property
    def captures_graphs(self) -> bool:
        return self.mode != "none" and self.compile_mode == CUDA_GRAPHS

    def wrap(self, module: nn.Module) -> Callable:
        if id(module) not in self.compiled:
            device = next(module.parameters()).device
            self.compiled[id(module)] = (GraphedModule(module, device, self.graphs_dispatch == "device-time")
                                         if self.compile_mode == CUDA_GRAPHS
                                         else torch.compile(module, dynamic=True, mode=self.compile_mode))
        return self.compiled[id(module)]

    def forget(self, module: nn.Module) -> None:
        """Drops the compiled wrapper of a model about to be freed (ids are reused afterwards)."""
        self.compiled.pop(id(module), None)
        self.failed.pop(id(module), None)

    def fail(self, module: nn.Module, error: BaseException) -> str:
        reason = f"compile failed, ran eager: {one_line(error)}"
        self.failed[id(module)] = reason
        return reason


def one_line(error: BaseException) -> str:
    lines = [line for line in str(error).strip().splitlines() if line.strip()]
    text = lines[0] if lines else ""
    return f"{type(error).__name__}: {text}"[:300]


def fallbacks_during(fn: Callable[[], object]) -> tuple[object, list[str]]:
    """Runs ``fn`` once and returns the dispatch fallbacks it warned about."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn()
    notes = sorted({str(w.message) for w in caught if "falling back" in str(w.message)})
    return out, notes


def peak_gib(fn: Callable[[], object], resident_bytes: int, device: torch.device) -> float:
    """The row's own resident bytes (weights, inputs, optimizer state) plus the most that one call
    allocates above what was allocated before it (``max_memory_allocated``), in GiB."""
    if device.type != "cuda":
        return float("nan")
    return (resident_bytes / 2**20 + harness.peak_memory_mib(fn, device)) / 1024


@dataclasses.dataclass
class Settings:
    device: torch.device
    scale_name: str
    warmup: int
    iters: int
    min_iters: int
    row_budget_s: float

    @property
    def scale(self) -> Scale:
        return SCALES[self.scale_name]


def measure(case: Case, settings: Settings, models: ModelCache, compiler: Compiler) -> dict:
    device, policy = settings.device, POLICIES[case.policy]
    row: dict = {}
    inference = torch.inference_mode() if case.mode != "train" else contextlib.nullcontext()
    with policy.flags():
        workload = make_workload(case, settings.scale, device, models)  # parameters outside inference mode
    with policy.flags(), inference:
        # train: inside the step; graphs: no weight-cast cache that outlives a capture
        scope = (policy.autocast_scope(device, cache=not compiler.captures_graphs) if case.mode != "train"
                 else contextlib.nullcontext())
        with scope, warnings.catch_warnings():
            _, notes = fallbacks_during(workload.once)
            warnings.filterwarnings("ignore", message=".*falling back.*")  # recorded once above
            call = workload.once
            reason = compiler.reason_not_to(case, workload.module)
            if reason is None:
                t0 = time.perf_counter()
                try:
                    if case.mode == "train":
                        captured = []
                        with compiler.step_dispatch():
                            # a capture's peak: its warm-up steps and the graph's pool, held from then on
                            capture_mib = harness.peak_memory_mib(lambda: captured.append(workload.captured_step()),
                                                                  device)
                            row["replay_rel_l2"], row["replay_update_rel_l2"] = step_replay_error(captured[0])
                        compiled_call = functools.partial(captured[0], *captured[0].static_inputs)
                    else:
                        compiled_call = workload.make_call(compiler.wrap(workload.module))
                        # a capture's peak: its warm-ups and the graph's pool, which it holds from then on
                        capture_mib = harness.peak_memory_mib(compiled_call, device)
                    if compiler.captures_graphs and case.mode != "train":
                        with compiler.wrap(workload.module).same_dispatch():  # the kernels the capture chose
                            reference = workload.once()
                        row["replay_rel_l2"] = replay_error(lambda: reference, compiled_call)
                    call = compiled_call
                    row["compile_s"] = time.perf_counter() - t0
                except Exception as error:  # noqa: BLE001 -- any compiler failure means: run eager
                    reason = compiler.fail(workload.module, error)
                compiler.spent_s += time.perf_counter() - t0
            row["compiled"] = reason is None
            if row["compiled"]:
                row["compile_mode"] = compiler.compile_mode
            if reason is not None:
                row["compile_note"] = reason
            t0 = time.perf_counter()
            call()
            harness.synchronize(device)
            one_call_s = time.perf_counter() - t0
            iters = max(settings.min_iters, min(settings.iters, int(settings.row_budget_s / max(one_call_s, 1e-9))))
            warmup = min(settings.warmup, max(1, iters // 5)) if iters < settings.iters else settings.warmup
            row["ms"] = harness.time_ms(call, warmup=warmup, iters=iters, device=device)
            row["iters"], row["warmup"] = iters, warmup
            row["peak_gib"] = peak_gib(call, workload.resident_bytes(), device)
            if row["compiled"] and compiler.captures_graphs:  # a replay allocates only its outputs' clones
                row["peak_gib"] = max(row["peak_gib"], (workload.resident_bytes() / 2**20 + capture_mib) / 1024)
    if notes:
        row["dispatch_note"] = "; ".join(notes)
    return row


def add_work(row: dict, case: Case, settings: Settings) -> None:
    try:
        # FLOPs depend on neither the policy nor the attention backend (the meta device runs the fused torch op).
        counted = dataclasses.replace(case, policy="fp32", backend=NO_BACKEND if case.decoder == "convstack-l" else "torch")
        work = count_work(counted, settings.scale_name)
    except Exception as error:  # noqa: BLE001 -- a model the meta device cannot run: no FLOPs, still a time
        row["flops_note"] = one_line(error)
        return
    row["gflop"] = work["total"] / 1e9
    row["attention_gflop"] = work["attention"] / 1e9
    if work["encoder"]:
        row["encoder_gflop"] = work["encoder"] / 1e9
    if "ms" in row:
        row["tflops"] = work["total"] / (row["ms"] * 1e-3) / 1e12
        row["floor_ms"] = floor_ms(work, POLICIES[case.policy], str(settings.device))
        row["time_over_floor"] = row["ms"] / row["floor_ms"]


# ---------------------------------------------------------------------------------------------
# the matrix
# ---------------------------------------------------------------------------------------------


def skip_reason(case: Case, scale: Scale) -> str | None:
    if case.size % UPSAMPLING:
        return f"size {case.size} is not a multiple of {UPSAMPLING} (the decoder's upsampling)"
    grid = case.size // UPSAMPLING
    if case.decoder == "nad" and grid < scale.kernel_size:
        return f"the {grid}x{grid} token grid is smaller than the {scale.kernel_size}x{scale.kernel_size} attention window"
    if case.backend != NO_BACKEND:
        reason = Attention.parse(case.backend).unavailable()
        if reason:
            return f"{case.backend}: {reason}"
    if case.mode == "model" and not model_available():
        return model_unavailable_reason()
    return None


def model_available() -> bool:
    return model_unavailable_reason() is None


@functools.lru_cache(maxsize=None)
def model_unavailable_reason() -> str | None:
    try:
        import surge.models.encoder  # noqa: F401
    except ImportError as error:
        return f"the full model cannot be built here: {one_line(error)}"
    return None


def cases(args) -> list[Case]:
    """Every configuration, in the order that spends the compile budget on the paper's rows first."""
    rows = []
    for size in args.sizes:
        for batch in args.batches:
            for policy in args.policies:
                for encoder in args.encoders:
                    mode = "decoder" if encoder == "none" else "model"
                    rows += rows_for(mode, encoder, policy, size, batch, args.backends)
                if not args.no_train:
                    for checkpointed in dict.fromkeys([False, args.grad_checkpointing]):
                        rows += rows_for("train", "none", policy, size, batch, args.backends, checkpointed)
    best = best_backend(args.backends)
    rows = [case for case in rows if case.decoder in args.decoders]
    return sorted(rows, key=lambda case: priority(case, best))


def rows_for(mode, encoder, policy, size, batch, backends, grad_checkpointing=False) -> list[Case]:
    out = [Case(mode, encoder, "convstack-l", NO_BACKEND, policy, size, batch, grad_checkpointing)]
    out += [Case(mode, encoder, "nad", backend, policy, size, batch, grad_checkpointing) for backend in backends]
    return out


_POLICY_RANK = {"fp32": 0, "tf32": 1, "bf16": 2, "fp32-strict": 3}
_MODE_RANK = {"decoder": 0, "model": 1, "train": 2}


def compile_tier(case: Case, best: str | None) -> int:
    """0: the targets (decoder alone, ConvStack-L and our best NAD, every policy); 1: the paper's
    full-model rows (fp32); 2: the released natten chain; 3: the rest."""
    ours = case.backend in (NO_BACKEND, best)
    if case.mode == "decoder" and ours:
        return 0
    if case.mode == "model" and ours and case.policy == PAPER_POLICY:
        return 1
    if case.mode == "decoder" and case.backend == "natten":
        return 2
    return 3


def priority(case: Case, best: str | None):
    return (not case.paper_row, compile_tier(case, best), _MODE_RANK[case.mode], ENCODERS.index(case.encoder),
            _POLICY_RANK.get(case.policy, 9), case.size, case.batch, case.decoder, case.backend)


def run_matrix(args, settings: Settings, ceilings_measured: dict | None = None) -> tuple[list[dict], list[dict], list[dict]]:
    """(rows, kernel profiles, part times); the part times (``--by-part``) need ``ceilings_measured``."""
    from tqdm import tqdm

    compiler = Compiler(args.compile, args.compile_budget_s, args.compile_mode, args.graphs_dispatch)
    models = ModelCache(compiler)
    todo = cases(args)
    rows = []
    bar = tqdm(todo, desc="decoder bench", unit="row", file=sys.stderr, disable=None)  # no bar in a log file
    try:
        measure_cases(args, settings, bar, models, compiler, rows)
    except KeyboardInterrupt:  # e.g. `timeout -s INT`: report the rows measured so far
        tqdm.write(f"interrupted after {len(rows)} of {len(todo)} rows: reporting those", file=sys.stderr)
        args.profile, args.scenes = False, 0  # out of time: write what was measured
    models.switch("none")
    try:
        profiles = profile_top_kernels(args, settings, models, compiler) if args.profile else []
    except KeyboardInterrupt:
        tqdm.write("interrupted while profiling: reporting the timings without profiles", file=sys.stderr)
        profiles, args.scenes = [], 0
    parts = []
    if args.by_part:
        try:
            parts = part_times(args, settings, models, ceilings_measured)
        except KeyboardInterrupt:
            tqdm.write("interrupted while timing the decoder parts: reporting the rest", file=sys.stderr)
    models.switch(None)
    add_ratios(rows)
    return sorted(rows, key=table_order), profiles, parts


def measure_cases(args, settings: Settings, bar, models: ModelCache, compiler: Compiler, rows: list[dict]) -> None:
    """Appends one row per case of ``bar`` to ``rows`` (as it goes, so an interrupted run keeps them)."""
    from tqdm import tqdm

    for case in bar:
        bar.set_postfix_str(f"{case.mode} {case.encoder} {case.decoder} {case.backend} {case.policy} {case.size}px b{case.batch}")
        row = case.key()
        reason = skip_reason(case, settings.scale)
        if reason:
            row["skipped"] = reason
        else:
            models.switch(case.encoder)
            try:
                row.update(measure(case, settings, models, compiler))
            except Exception as error:  # noqa: BLE001 -- one failing configuration must not end the run
                row["error"] = one_line(error)
                if args.verbose:
                    traceback.print_exc()
                if isinstance(error, torch.cuda.OutOfMemoryError) or "out of memory" in str(error):
                    gc.collect()  # the failed call's tensors; the cached models stay
                    torch.cuda.empty_cache()
            add_work(row, case, settings)
        rows.append(row)
        tqdm.write(summary_line(row), file=sys.stderr)


def summary_line(row: dict) -> str:
    what = f"{row['mode']:7s} {row['encoder']:8s} {row['decoder']:11s} {row['backend']:14s} {row['policy']:11s} {row['size']:5d} b{row['batch']}"
    what += " checkpointed" if row.get("grad_checkpointing") else ""
    if "ms" in row:
        return f"{what}  {row['ms']:9.3f} ms  {ran(row):8s}"
    return f"{what}  {row.get('skipped') or row.get('error')}"


def table_order(row: dict):
    return (_MODE_RANK[row["mode"]], ENCODERS.index(row["encoder"]), row["size"], row["batch"],
            list(POLICIES).index(row["policy"]), DECODERS.index(row["decoder"]), row["backend"])


def add_ratios(rows: list[dict]) -> None:
    """NAD / ConvStack-L time and peak memory at the same mode, encoder, policy, size, batch and
    gradient checkpointing."""
    def group(row):
        return row["mode"], row["encoder"], row["policy"], row["size"], row["batch"], row.get("grad_checkpointing")

    baseline = {group(r): r for r in rows if r["decoder"] == "convstack-l" and "ms" in r}
    for row in rows:
        base = baseline.get(group(row))
        if row["decoder"] != "nad" or base is None or "ms" not in row:
            continue
        row["vs_convstack"] = row["ms"] / base["ms"]
        if math.isfinite(row.get("peak_gib", math.nan)) and base.get("peak_gib"):
            row["mem_vs_convstack"] = row["peak_gib"] / base["peak_gib"]
        if row.get("compiled") != base.get("compiled"):
            row["ratio_note"] = "compiled and eager rows compared"


# ---------------------------------------------------------------------------------------------
# quality cost of each policy
# ---------------------------------------------------------------------------------------------


def normal_angle_deg(pred: Tensor, ref: Tensor) -> float:
    """MAE_normal of ``pred`` against ``ref`` ([H, W, 3]) over pixels where ``ref`` defines a normal."""
    mask = torch.ones(ref.shape[:-1], dtype=torch.bool, device=ref.device)
    try:
        from surge.metrics import mae_normal
    except ImportError:
        from surge.geometry import point_map_normals

        ref_n, valid = point_map_normals(ref, mask)
        pred_n, _ = point_map_normals(pred, mask)
        cos = (pred_n * ref_n).sum(-1)
        sin = torch.linalg.cross(pred_n, ref_n, dim=-1).norm(dim=-1)
        return float(torch.rad2deg(torch.atan2(sin, cos))[valid].mean())
    return mae_normal(pred, ref, mask)


def scene_images(count: int, size: int, device) -> tuple[Tensor, str]:
    try:
        from surge.data.synthetic import render_scene
    except ImportError:
        return torch.rand(count, 3, size, size, device=device), "random images"
    images = [torch.from_numpy(render_scene(seed, size, size)["image"]).permute(2, 0, 1) for seed in range(count)]
    return torch.stack(images).to(device).float() / 255, "synthetic scenes"


def encoder_features(images: Tensor, scale: Scale, grid: int, device) -> tuple[list[Tensor], str]:
    """Per-image channels-last decoder inputs from DINOv2-L (random weights, bf16), as SurGe makes
    them; random features where the encoder cannot run."""
    features = decoder_inputs(images.shape[0], grid, scale, device)
    try:
        torch.manual_seed(0)
        with torch.device(device):
            encoder = build_encoder("dinov2-l", scale).eval()
        with torch.inference_mode():
            encoded = torch.cat([encoder(image[None], grid, grid).float() for image in images]).permute(0, 2, 3, 1)
        features[0] = torch.cat([encoded, features[0][..., -2:]], dim=-1)
        source = "DINOv2-L features (random weights, bf16 autocast)"
    except Exception as error:  # noqa: BLE001 -- the decoder's precision cost is measured either way
        source = f"random features ({one_line(error)})"
    return features, source


def policy_errors(points: dict[str, Tensor]) -> list[dict]:
    """Relative L2 and MAE_normal of each policy's points ([scenes, H, W, 3]) against fp32-strict's."""
    ref = points["fp32-strict"]
    rows = []
    for name, pred in points.items():
        if name == "fp32-strict":
            continue
        rel = [float((p - r).norm() / r.norm()) for p, r in zip(pred, ref)]
        angle = [normal_angle_deg(p, r) for p, r in zip(pred, ref)]
        rows.append({"policy": name, "scenes": len(rel), "points_rel_l2": sum(rel) / len(rel),
                     "points_rel_l2_max": max(rel), "mae_normal_deg": sum(angle) / len(angle),
                     "mae_normal_deg_max": max(angle)})
    return rows


def trained_quality_rows(args, settings: Settings) -> tuple[list[dict], str]:
    """The policies' cost with trained weights (``--weights``, a folder in the released format): the
    whole model on the synthetic scenes, encoder and decoder as loaded, the policy on the decoder."""
    from surge.models.surge import SurGe

    device = settings.device
    size = 512 if 512 in args.sizes else args.sizes[0]
    images, image_source = scene_images(args.scenes, size, device)
    model = FullModel(SurGe.from_pretrained(args.weights, map_location=device).to(device)).eval()
    decoder = "nad" if hasattr(model.decoder, "set_attention") else "convstack-l"
    backend = best_backend(args.backends) if decoder == "nad" else NO_BACKEND
    set_attention(model, None if backend in (None, NO_BACKEND) else Attention.parse(backend))
    points = {}
    for name in dict.fromkeys(["fp32-strict", *args.policies]):
        policy = POLICIES[name]
        model.decoder_autocast = policy.autocast is not None
        with policy.flags(), policy.autocast_scope(device), torch.inference_mode(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*falling back.*")
            points[name] = torch.cat([model(image[None], (size // UPSAMPLING) ** 2).float() for image in images])
    rows = [{"decoder": decoder, "backend": backend, "policy": row["policy"], "size": size, **row}
            for row in policy_errors(points)]
    return rows, f"{image_source} at {size} px; trained weights from {pathlib.Path(args.weights).name}"


def quality_rows(args, settings: Settings) -> tuple[list[dict], str]:
    """Relative L2 of the points and MAE_normal of each policy's output against fp32-strict's."""
    if args.weights:
        return trained_quality_rows(args, settings)
    device, scale = settings.device, settings.scale
    size = 512 if 512 in args.sizes else args.sizes[0]
    images, image_source = scene_images(args.scenes, size, device)
    with POLICIES["fp32-strict"].flags():
        features, feature_source = encoder_features(images, scale, size // UPSAMPLING, device)
    rows = []
    for decoder in DECODERS:
        backend = NO_BACKEND if decoder == "convstack-l" else best_backend(args.backends)
        if backend is None or skip_reason(Case("decoder", "none", decoder, backend, "fp32", size, 1), scale):
            continue
        torch.manual_seed(0)
        with torch.device(device):
            model = Head(build_decoder(decoder, scale)).eval()
        set_attention(model, None if backend == NO_BACKEND else Attention.parse(backend))
        outputs = {}
        for name in dict.fromkeys(["fp32-strict", *args.policies]):
            policy = POLICIES[name]
            with policy.flags(), policy.autocast_scope(device), torch.inference_mode(), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*falling back.*")
                outputs[name] = torch.cat([remap_points(model([f[i : i + 1] for f in features]))
                                           for i in range(images.shape[0])])
        rows += [{"decoder": decoder, "backend": backend, "policy": row["policy"], "size": size, **row}
                 for row in policy_errors(outputs)]
        del model
    return rows, f"{image_source} at {size} px, {feature_source}; decoders with random weights"


def best_backend(backends: Sequence[str]) -> str | None:
    """Our fastest available NAD attention: the first of --backends that runs the fused op here
    (natten, the released chain, only when none does)."""
    runnable = [name for name in backends if Attention.parse(name).unavailable() is None]
    ours = [name for name in runnable if Attention.parse(name).fused]
    return (ours or runnable or [None])[0]


# ---------------------------------------------------------------------------------------------
# per-kernel profile
# ---------------------------------------------------------------------------------------------


def profile_top_kernels(args, settings: Settings, models: ModelCache, compiler: Compiler, top: int = 15) -> list[dict]:
    """Top CUDA kernels (CPU ops on a CPU) by self time, for each decoder at 512 px batch 1, as timed
    (compiled or captured where the row was): a forward in bf16 and fp32, and, with the training rows,
    a bf16 training step (eager, or captured whole in the cuda-graphs mode), with the step's summed
    kernel time beside its host time: which of the two sets the step's wall time."""
    device = settings.device
    size = 512 if 512 in args.sizes else args.sizes[0]
    kinds = [("decoder", "bf16"), ("decoder", "fp32")] + ([("train", "bf16")] if not args.no_train else [])
    results = []
    for decoder in DECODERS:
        backend = NO_BACKEND if decoder == "convstack-l" else best_backend(args.backends)
        for mode, policy in kinds:
            case = Case(mode, "none", decoder, backend or "torch", policy, size, 1)
            if backend is None or skip_reason(case, settings.scale):
                continue
            with POLICIES[policy].flags():
                workload = make_workload(case, settings.scale, device, models)
            compiled = compiler.compiled.get(id(workload.module)) if mode == "decoder" else None
            call = workload.make_call(compiled) if compiled is not None else workload.once
            captured = mode == "train" and compiler.captures_graphs and compiler.reason_not_to(case, workload.module) is None
            try:
                with POLICIES[policy].flags(), contextlib.ExitStack() as scope:
                    if mode == "decoder":  # a training step opens its own autocast region and needs autograd
                        scope.enter_context(POLICIES[policy].autocast_scope(device))
                        scope.enter_context(torch.inference_mode())
                    if captured:  # as its row ran: the whole step replayed (its capture's warm-ups untimed)
                        with compiler.step_dispatch():
                            step = workload.captured_step()
                        call = functools.partial(step, *step.static_inputs)
                    profiled = harness.profile_step(call, calls=5, top=top, device=device)
                    if device.type == "cuda":  # the eager decoders wait for their host: where it goes
                        profiled["host_ops"] = harness.profile_step(call, calls=5, top=top, device=device,
                                                                    host=True)["host_ops"]
            except Exception as error:  # noqa: BLE001
                results.append({"mode": mode, "decoder": decoder, "backend": backend, "policy": policy,
                                "error": one_line(error)})
                continue
            how = "CUDA graphs" if captured or (compiled is not None and compiler.captures_graphs) else (
                "compiled" if compiled is not None else "eager")
            results.append({"mode": mode, "decoder": decoder, "backend": backend, "policy": policy, "size": size,
                            "compiled": compiled is not None or captured, "ran": how, "calls_profiled": 5, **profiled})
    return results


def part_times(args, settings: Settings, models: ModelCache, ceilings_measured: dict, calls: int = 5) -> list[dict]:
    """Kernel time of each decoder part (every stage's input projection, blocks, output projection,
    upsampling: ``roofline.decoder_parts``; ``harness.range_kernel_ms``: the kernels that run inside the
    part's GPU-side span, not the span itself, ``span_ms``) in one eager forward at 512 px, batch 1, beside its floor
    from ``roofline.part_floors`` at this run's measured ceilings, for both decoders and each policy.
    On a CPU the times are the parts' host times (device time is NaN)."""
    from torch.profiler import ProfilerActivity, profile, record_function

    from benchmarks import roofline

    device = settings.device
    size = 512 if 512 in args.sizes else args.sizes[0]
    rows = []
    for decoder in DECODERS:
        backend = NO_BACKEND if decoder == "convstack-l" else best_backend(args.backends)
        attention = None if backend in (None, NO_BACKEND) else Attention.parse(backend)
        from surge.models.nad import FUSED_BLOCK_MAX_WIDTH

        fused_block = (attention.block_max_width or FUSED_BLOCK_MAX_WIDTH) if attention and attention.block else 0
        block_tail = bool(attention and attention.tail)
        for policy in args.policies:
            case = Case("decoder", "none", decoder, backend or "torch", policy, size, 1)
            if backend is None or skip_reason(case, settings.scale) or policy not in roofline.POLICY_DTYPES:
                continue
            floors = {r["part"]: r for r in roofline.part_floors(
                decoder, size, 1, policy, settings.scale, ceilings_measured, block_tail, fused_block)}
            with POLICIES[policy].flags():
                workload = make_workload(case, settings.scale, device, models)
            ranges: list = []

            def enter(label):
                ranges.append(record_function(label))
                ranges[-1].__enter__()

            def leave(label):
                ranges.pop().__exit__(None, None, None)

            activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
            with POLICIES[policy].flags(), POLICIES[policy].autocast_scope(device), torch.inference_mode():
                for _ in range(3):
                    workload.once()
                harness.synchronize(device)
                with roofline.entering_parts(workload.module, enter, leave), profile(activities=activities) as prof:
                    for _ in range(calls):
                        workload.once()
                    harness.synchronize(device)
            measured = {e.key: e for e in prof.key_averages() if e.key in floors}
            kernel_ms = harness.range_kernel_ms(prof, floors) if device.type == "cuda" else {}
            for part, floor in floors.items():
                event = measured.get(part)
                device_ms = kernel_ms[part] / calls if event is not None and part in kernel_ms else float("nan")
                span_ms = harness.event_device_ms(event) / calls if event is not None and kernel_ms else float("nan")
                host_ms = event.cpu_time_total / 1e3 / calls if event is not None else float("nan")
                rows.append({"decoder": decoder, "backend": backend, "policy": policy, "size": size, "part": part,
                             "floor_ms": floor["floor_ms"], "device_ms": device_ms, "span_ms": span_ms,
                             "host_ms": host_ms,
                             "x_floor": device_ms / floor["floor_ms"] if floor["floor_ms"] else float("nan")})
    return rows


# ---------------------------------------------------------------------------------------------
# report: markdown and plots
# ---------------------------------------------------------------------------------------------


def headline_rows(rows: list[dict]) -> list[dict]:
    """DESIGN section 7's decoder targets, from the 512 px batch-1 decoder rows."""
    # A NAD row is compared with the ConvStack-L row of the same compile state (and, in a merged
    # result, the same run).
    timed = {(r["decoder"], r["backend"], r["policy"], ran(r), r.get("run", 0)): r for r in rows
             if r["mode"] == "decoder" and r["size"] == 512 and r["batch"] == 1 and "ms" in r}
    out = []
    order = lambda key: ((BACKENDS + (key[0],)).index(key[0]), key[1:])  # noqa: E731
    nad_keys = sorted({(b, how_ran, run) for d, b, _, how_ran, run in timed if d == "nad"}, key=order)
    for backend, how_ran, run in nad_keys:
        def pair(nad_policy, conv_policy):
            return (timed.get(("nad", backend, nad_policy, how_ran, run)),
                    timed.get(("convstack-l", NO_BACKEND, conv_policy, how_ran, run)))

        how = {"backend": backend, "ran": how_ran, **({"run": run} if any("run" in r for r in rows) else {})}
        for policy in ("fp32-strict", "tf32", "bf16"):
            nad, conv = pair(policy, policy)
            if nad and conv:
                out.append({"comparison": f"NAD ({policy}) / ConvStack-L ({policy})", **how,
                            "nad_ms": nad["ms"], "convstack_ms": conv["ms"], "ratio": nad["ms"] / conv["ms"],
                            "target": "<= 0.8 (FLOP ratio 0.76)"})
        nad, conv = pair("tf32", PAPER_POLICY)
        if nad and conv:
            out.append({"comparison": "NAD (tf32) / ConvStack-L (fp32: torch defaults)", **how,
                        "nad_ms": nad["ms"], "convstack_ms": conv["ms"], "ratio": nad["ms"] / conv["ms"],
                        "target": "<= 0.8 (paper 2.28)"})
        nad, conv = pair(PAPER_POLICY, PAPER_POLICY)
        if nad and conv and math.isfinite(nad.get("peak_gib", math.nan)):
            out.append({"comparison": "peak memory NAD / ConvStack-L (fp32)", **how,
                        "nad_gib": nad["peak_gib"], "convstack_gib": conv["peak_gib"],
                        "ratio": nad["peak_gib"] / conv["peak_gib"], "target": "<= 1.0 (paper 0.88 / 0.72)"})
    return out


def paper_table_rows(rows: list[dict]) -> list[dict]:
    """The paper's table (decoders in fp32, encoders bf16) beside ours, at 512 px batch 1."""
    out = []
    for r in rows:
        if r["policy"] != PAPER_POLICY or r["size"] != 512 or r["batch"] != 1 or r["mode"] == "train" or "ms" not in r:
            continue
        paper = PAPER_TABLE.get((r["encoder"], r["decoder"]))
        out.append({"encoder": ENCODER_LABEL[r["encoder"]], "decoder": DECODER_LABEL[r["decoder"]],
                    "backend": r["backend"], "ran": ran(r), "ms": r["ms"],
                    "relative": r.get("vs_convstack", 1.0 if r["decoder"] == "convstack-l" else None),
                    "peak_gib": r.get("peak_gib"), "paper_ms": paper[0] if paper else None,
                    "paper_gib": paper[1] if paper else None})
    return out


TABLE_COLUMNS = ("run", "mode", "encoder", "decoder", "backend", "policy", "size", "batch", "grad_checkpointing",
                 "ran", "ms",
                 "vs_convstack", "peak_gib", "mem_vs_convstack", "gflop", "tflops", "floor_ms",
                 "time_over_floor", "iters", "skipped", "error", "compile_note", "dispatch_note")


def _select(rows: list[dict], columns: Sequence[str]) -> list[dict]:
    present = [c for c in columns if any(c in r for r in rows)]
    return [{c: r.get(c, "") for c in present} for r in rows]


def write_report(result: dict, json_path: pathlib.Path) -> pathlib.Path:
    """Markdown (headline, the paper's table, all rows, quality, profiles) and plots beside the JSON."""
    env = result["env"]
    # for the plots' labels: a merged result's rows carry their run's compile mode, a single run's is global
    rows = [dict(row, compile_mode=row.get("compile_mode", result.get("compile_mode", "default")))
            for row in result["rows"]]
    rows = [dict(row, ran=ran(row)) for row in rows]
    stem = json_path.with_suffix("")
    pictures = [p for p in (plot_latency(rows, stem.with_name(stem.name + "_latency.png")),
                            plot_ratio(rows, stem.with_name(stem.name + "_ratio.png"))) if p]
    parts = [
        f"# NAD vs ConvStack-L on {env['card']} ({env['date']})\n",
        f"`{env['command']}` at commit {env['commit']}, torch {env['torch']}, triton {env['triton']}, "
        f"driver {env['driver']}. {result.get('notes', '')}\n",
        "## Targets (decoder alone, 512 x 512, batch 1)\n", harness.markdown_table(headline_rows(rows)), "",
        "## The paper's table (decoders fp32 = torch defaults, encoders bf16 autocast)\n",
        harness.markdown_table(paper_table_rows(rows)), "",
    ]
    if env.get("merged"):
        runs = [{"run": i, "file": e["file"], "commit": e["commit"], "date": e["date"], "compile_mode": e.get("compile_mode"),
                 "command": f"`{e['command']}`"} for i, e in enumerate(env["merged"])]
        parts += ["## Runs merged here\n", harness.markdown_table(runs), ""]
    parts += [f"![{p.stem}]({p.name})\n" for p in pictures]
    parts += ["## All rows\n", harness.markdown_table(_select(rows, TABLE_COLUMNS)), ""]
    if result.get("quality"):
        parts += [f"## Quality cost of each policy against fp32-strict\n\n{result.get('quality_source', '')}\n",
                  harness.markdown_table(result["quality"]), ""]
    if result.get("parts"):
        parts += ["## Decoder parts against their floors (eager, kernel time per forward)\n",
                  "Floors: `benchmarks/roofline.py --by-part` at this run's measured ceilings (each op a kernel that "
                  "reads its inputs and writes its outputs once; NAD's fused blocks charged as one kernel). "
                  "A part's time is the kernels that start inside its range's span on the GPU timeline (the "
                  "innermost one), Triton's included; before 2026-12-24 (third run) it was the kernels tied to the "
                  "range's ops, which missed Triton's (NAD's blocks read low).\n",
                  harness.markdown_table(parts_table(result["parts"])), ""]
    for prof in result.get("profiles", []):
        if "kernels" not in prof:
            parts += [f"## Top kernels: {DECODER_LABEL[prof['decoder']]} {prof.get('mode', 'decoder')}, "
                      f"{prof['policy']}: {prof.get('error')}\n"]
            continue
        what = "training step" if prof.get("mode") == "train" else "forward"
        how = prof.get("ran", "compiled" if prof.get("compiled") else "eager")  # results before "ran" was kept
        title = f"{DECODER_LABEL[prof['decoder']]} ({prof['backend']}) {what}, {prof['policy']}, {prof['size']} px, {how}"
        totals = (f"Per call (profiled, {prof['calls_profiled']} calls): host {prof['host_ms_per_call']:.3f} ms, "
                  f"kernels {prof['device_ms_per_call']:.3f} ms.\n" if "device_ms_per_call" in prof else "")
        parts += [f"## Top kernels: {title}\n", totals, harness.markdown_table(prof["kernels"]), ""]
        if prof.get("host_ops"):
            parts += [f"## Top host operations (self CPU time): {title}\n", harness.markdown_table(prof["host_ops"]), ""]
    md = json_path.with_suffix(".md")
    md.write_text("\n".join(parts))
    return md


def parts_table(parts: list[dict]) -> list[dict]:
    """One row per (policy, part): each decoder's floor, device time and their ratio side by side, then
    each decoder's total."""
    by_key: dict[tuple, dict] = {}
    for r in parts:
        label = DECODER_LABEL[r["decoder"]]
        row = by_key.setdefault((r["policy"], r["part"]), {"policy": r["policy"], "part": r["part"]})
        row.update({f"{label} floor ms": r["floor_ms"], f"{label} ms": r["device_ms"], f"{label} x floor": r["x_floor"]})
    rows = list(by_key.values())
    for policy in dict.fromkeys(r["policy"] for r in parts):
        total = {"policy": policy, "part": "total"}
        for decoder in dict.fromkeys(r["decoder"] for r in parts):
            mine = [r for r in parts if r["policy"] == policy and r["decoder"] == decoder]
            floor, ms = sum(r["floor_ms"] for r in mine), sum(r["device_ms"] for r in mine)
            label = DECODER_LABEL[decoder]
            total.update({f"{label} floor ms": floor, f"{label} ms": ms, f"{label} x floor": ms / floor if floor else None})
        rows.append(total)
    return rows


def graph_breaks(args, settings: Settings) -> list[dict]:
    """What torch.compile's tracing makes of the NAD at 512 px, batch 1, per backend and policy (dynamo's
    ``explain``: graphs, breaks and their first reasons; no Inductor compile): a compiled row slower than
    eager is first a question of how many graphs it runs."""
    rows = []
    for backend in [b for b in args.backends if b != NO_BACKEND]:
        for policy_name in args.policies:
            case = Case("decoder", "none", "nad", backend, policy_name, 512 if 512 in args.sizes else args.sizes[0], 1)
            if skip_reason(case, settings.scale) is not None:
                continue
            policy = POLICIES[policy_name]
            with policy.flags():
                workload = make_workload(case, settings.scale, settings.device)
            torch._dynamo.reset()
            with policy.flags(), policy.autocast_scope(settings.device), torch.inference_mode():
                explained = workload.make_call(lambda x: torch._dynamo.explain(workload.module)(x))()
            reasons = list(dict.fromkeys(one_line_reason(b) for b in explained.break_reasons))
            rows.append({"backend": backend, "policy": policy_name, "size": case.size, "graphs": explained.graph_count,
                         "breaks": explained.graph_break_count, "ops": explained.op_count,
                         "reasons": " / ".join(reasons[:4]) or "-"})
            print(f"graph breaks: {backend} {policy_name}: {explained.graph_count} graphs, "
                  f"{explained.graph_break_count} breaks", file=sys.stderr)
    torch._dynamo.reset()
    return rows


def one_line_reason(record) -> str:
    frame = record.user_stack[-1] if getattr(record, "user_stack", None) else None
    where = f" at {pathlib.Path(frame.filename).name}:{frame.lineno}" if frame is not None else ""
    return f"{str(record.reason).splitlines()[0][:160]}{where}"


def ran(row: dict) -> str:
    """How a row ran: eager, compiled (with its torch.compile mode unless the default), or CUDA graphs."""
    if not row.get("compiled"):
        return "eager"
    mode = row.get("compile_mode", "default")
    if mode == CUDA_GRAPHS:
        return "CUDA graphs"
    return "compiled" if mode == "default" else f"compiled {mode}"


def _compiled(row: dict) -> str:
    return "" if not row.get("compiled") else f", {ran(row)}"


def _label(row: dict) -> str:
    backend = "" if row["backend"] == NO_BACKEND else row["backend"]
    details = ", ".join(filter(None, [backend, _compiled(row).removeprefix(", ")]))
    return DECODER_LABEL[row["decoder"]] + (f" ({details})" if details else "")


def plot_latency(rows: list[dict], path: pathlib.Path):
    chosen = [r for r in rows if r["mode"] == "decoder" and r["batch"] == min(x["batch"] for x in rows)]
    return plots.panels(chosen, path, panel_key="policy", label=_label, x="size", y="ms", xlabel="output side (px)",
                        ylabel="decoder latency (ms)", title="Decoder latency vs resolution, batch 1")


def plot_ratio(rows: list[dict], path: pathlib.Path):
    chosen = [r for r in rows if r["decoder"] == "nad" and r["mode"] != "train"]
    setting = lambda r: "decoder alone" if r["encoder"] == "none" else f"with {ENCODER_LABEL[r['encoder']]}"  # noqa: E731
    label = lambda r: f"{r['backend']}, {setting(r)}, batch {r['batch']}{_compiled(r)}"  # noqa: E731
    styles = plots.line_styles(chosen, label, color=lambda r: r["backend"], linestyle=setting,
                               marker=lambda r: r["batch"])
    return plots.panels(chosen, path, panel_key="policy", label=label, x="size", y="vs_convstack",
                        xlabel="output side (px)", ylabel="NAD / ConvStack-L time", log_y=False, reference=1.0,
                        title="NAD / ConvStack-L latency (same policy)", styles=styles)


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------


def surge_ops_backends() -> dict:
    import surge_ops

    return surge_ops.backends()


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                        help="cuda or cpu (default: cuda when present)")
    parser.add_argument("--quick", action="store_true",
                        help="512 px, batch 1, every policy and backend, decoder alone + DINOv2-L model + training "
                             "step, compile budget 120 s (under ~5 min on an H100)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="results folder (default benchmarks/results)")
    parser.add_argument("--policies", nargs="+", choices=list(POLICIES), default=list(POLICIES))
    parser.add_argument("--sizes", type=int, nargs="+", default=None,
                        help="output sides in px, multiples of 16 (default 256 512 768 1024; --quick: 512)")
    parser.add_argument("--batches", type=int, nargs="+", default=None, help="batch sizes (default 1 8; --quick: 1)")
    parser.add_argument("--decoders", nargs="+", choices=DECODERS, default=list(DECODERS),
                        help="the decoders whose rows run (default both; convstack-l alone: its best mode, e.g. "
                             "--compile-mode reduce-overhead, beside NAD's rows of another call)")
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS),
                        help="NAD attention: block (each block one surge_ops.nad_block call, the model's default "
                             "on a GPU; block-256 fuses blocks up to 256 channels instead of 128), cuda, triton, triton-tma, torch "
                             "(the fused op on that backend), natten (the released unfused chain), "
                             "unfused-<backend>; a '+tail' suffix "
                             "(cuda+tail) also ends every NAD block in the fused proj + MLP + residual op "
                             "(default: %(default)s)")
    parser.add_argument("--encoders", nargs="+", choices=ENCODERS, default=None,
                        help="none = decoder alone; dinov2-l / dinov2-g = full model (random weights) "
                             "(default: all; --quick: none dinov2-l)")
    parser.add_argument("--no-train", action="store_true", help="skip the training-step rows")
    parser.add_argument("--grad-checkpointing", action="store_true",
                        help="add training rows where both decoders recompute their blocks in the backward "
                             "(StagedDecoder.set_grad_checkpointing): time and peak memory of that trade")
    parser.add_argument("--scale", choices=list(SCALES), default=None,
                        help="paper widths (1024..64, 3 blocks, k=9, DINOv2 L/g) or tiny ones for a CPU "
                             "(default: paper on cuda, tiny on cpu)")
    parser.add_argument("--compile", choices=("auto", "all", "none"), default="auto",
                        help="auto: compile the 512 px batch-1 inference rows (the paper's protocol) while the "
                             "budget lasts, eager elsewhere; all: every inference row (with --compile-mode "
                             f"{CUDA_GRAPHS}, every training row too); none: eager only")
    parser.add_argument("--compile-mode", choices=("default", "reduce-overhead", "max-autotune-no-cudagraphs", CUDA_GRAPHS),
                        default="default",
                        help="torch.compile mode of the compiled rows: default is the paper's protocol; reduce-overhead "
                             "replays CUDA graphs, which removes the per-call host time of every op (ours and cuDNN's); "
                             f"{CUDA_GRAPHS} is no torch.compile: the eager model captured into a CUDA graph per input "
                             "shape and replayed, as SurGe.infer runs (seconds to capture where Inductor takes minutes); a "
                             "training row's whole step (forward, loss, backward, capturable AdamW) as one graph "
                             "(surge.train.captured_step), checked against the same step run eagerly")
    parser.add_argument("--graph-breaks", action="store_true",
                        help="only trace the NAD of each --backends and --policies with torch._dynamo.explain "
                             "(512 px, batch 1) and write its graphs, graph breaks and their reasons; no timing")
    parser.add_argument("--param-grads", choices=("gemm", "autograd"), default="gemm",
                        help="the decoders' Linear and conv layers in a 16-bit training step on a GPU: their "
                             "parameter gradients as fp32-result GEMMs (surge.models.gemm_grads, the default; a "
                             "conv's bias only) or autograd's (16-bit GEMMs and torch's sum, then casts)")
    parser.add_argument("--adamw", choices=ADAMW_FORMS, default="fused",
                        help="the training rows' AdamW on a GPU: fused (one kernel for all parameters, the trainer's "
                             "default there) or foreach (torch's multi-tensor default)")
    parser.add_argument("--graphs-dispatch", choices=("device-time", "eager"), default="device-time",
                        help=f"--compile-mode {CUDA_GRAPHS}: which surge_ops backends a capture records; device-time "
                             "(as SurGe.infer): inside surge_ops.device_time_only(), the least device time whatever the "
                             "host time per launch (the TMA main loop on Hopper); eager: what an eager call picks")
    parser.add_argument("--eager-dispatch", choices=("eager", "device-time"), default="eager",
                        help="the eager and training rows: which surge_ops backends backend=None picks; eager (what a "
                             "user's call gets: host time counts), or device-time (inside surge_ops.device_time_only(): "
                             "the least device time, the TMA main loop on Hopper), to see which one a device-bound "
                             "step such as training would rather have")
    parser.add_argument("--triton-launch", choices=_launch.PATHS, default=_launch.current_path(),
                        help="how surge_ops launches its Triton kernels: cached (the default: a repeated call's "
                             "compiled kernel straight to Triton's launcher) or triton (Triton's own per-call path; "
                             "as SURGE_TRITON_LAUNCH=triton)")
    parser.add_argument("--weight-casts", choices=("cached", "autocast"), default="cached",
                        help="the decoders' weight casts under autocast at inference: cached (the default: cast once "
                             "per weight version, surge.models.weight_casts; bf16 rows only) or autocast (recast at "
                             "every call, as torch does)")
    parser.add_argument("--compile-budget-s", type=float, default=None,
                        help="stop starting new compilations after this many seconds (default: unlimited; --quick: 120)")
    parser.add_argument("--cudnn-benchmark", action=argparse.BooleanOptionalAction, default=True,
                        help="torch.backends.cudnn.benchmark for every row (default on: ConvStack-L at its best, "
                             "cuDNN's fastest algorithm per shape; NAD's convolutions get the same)")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--iters", type=int, default=50, help="timed iterations (median reported)")
    parser.add_argument("--row-budget-s", type=float, default=None,
                        help="time a slow row fewer times (at least 5) so it takes about this long "
                             "(default 20; --quick: 5)")
    parser.add_argument("--scenes", type=int, default=3, help="scenes for the quality comparison (0: skip it)")
    parser.add_argument("--weights", type=pathlib.Path, default=None, metavar="DIR",
                        help="a trained SurGe (config.json + model.safetensors, the released format) for the "
                             "quality comparison; without it the decoders have random weights, whose point maps "
                             "are no surfaces, so their MAE_normal says little")
    parser.add_argument("--by-part", action="store_true",
                        help="also time each decoder part (every stage's input projection, blocks, output projection, "
                             "upsampling) eagerly at 512 px, batch 1, per policy, beside its floor "
                             "(benchmarks/roofline.py --by-part at this run's measured ceilings)")
    parser.add_argument("--profile", action="store_true",
                        help="add the top 15 kernels (and, on a GPU, host operations) of each decoder at 512 px, "
                             "bf16 and fp32 (torch profiler)")
    parser.add_argument("--plots-only", type=pathlib.Path, metavar="RESULT.json",
                        help="regenerate the markdown and plots of a saved result and exit")
    parser.add_argument("--merge", type=pathlib.Path, nargs="+", metavar="RESULT.json",
                        help="merge the results of several runs on one card into decoder_merged_<card>_<date>.json "
                             "(in --out, default the first file's folder), with its markdown and plots, and exit")
    parser.add_argument("--verbose", action="store_true", help="print tracebacks of failing rows")
    args = parser.parse_args(argv)
    quick = args.quick
    args.sizes = args.sizes or ([512] if quick else [256, 512, 768, 1024])
    args.batches = args.batches or ([1] if quick else [1, 8])
    args.encoders = args.encoders or (["none", "dinov2-l"] if quick else list(ENCODERS))
    args.compile_budget_s = args.compile_budget_s if args.compile_budget_s is not None else (120.0 if quick else math.inf)
    args.row_budget_s = args.row_budget_s or (5.0 if quick else 20.0)
    args.scale = args.scale or ("paper" if torch.device(args.device).type == "cuda" else "tiny")
    for backend in args.backends:
        try:
            attention = Attention.parse(backend)
        except ValueError as error:
            parser.error(f"--backends: {error}")
        known = set(surge_ops_backends().get("na2d_qknorm_rope" if attention.fused else "na2d", ()))
        if attention.backend is not None and attention.backend not in known:
            parser.error(f"--backends: unknown backend {backend!r} (known: {', '.join(sorted(known))})")
    if args.weights is not None and not (args.weights / "config.json").is_file():
        parser.error(f"--weights: {args.weights} holds no config.json (expected a SurGe folder: config.json + "
                     "model.safetensors)")
    return args


def main(argv=None) -> pathlib.Path:
    args = parse_args(argv)
    if args.merge:
        path = merge_results(args.merge, args.out)
        print(f"wrote {path} and {path.with_suffix('.md').name} with its plots")
        return path
    if args.plots_only:
        result = json.loads(args.plots_only.read_text())
        md = write_report(result, args.plots_only)
        print(f"wrote {md} and its plots")
        return args.plots_only
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device (use --device cpu)")
    torch.backends.cudnn.benchmark = args.cudnn_benchmark
    settings = Settings(device, args.scale, args.warmup, args.iters, min(5, args.iters), args.row_budget_s)
    if device.type == "cuda" and "natten" in args.backends and Attention.parse("natten").unavailable() is None:
        harness.allow_natten_flex_compile()  # eager flex attention runs out of memory at 512^2 tokens
    started = time.perf_counter()
    if args.graph_breaks:
        path = harness.write_results(NAME + "_graph_breaks", graph_breaks(args, settings), device=device,
                                     out_dir=args.out)
        print(f"wrote {path}")
        return path
    measured_ceilings = ceilings(device, args.policies)
    _adamw["form"] = args.adamw
    with (_launch.launch_path(args.triton_launch), weight_casts.enabled(args.weight_casts == "cached"),
          gemm_grads.enabled(args.param_grads == "gemm"), surge_ops.device_time_only(args.eager_dispatch == "device-time")):
        rows, profiles, parts = run_matrix(args, settings, measured_ceilings)
    extra = {"scale": dataclasses.asdict(settings.scale), "natten": natten_note(), "compile": args.compile,
             "compile_mode": args.compile_mode, "graphs_dispatch": args.graphs_dispatch,
             "eager_dispatch": args.eager_dispatch, "adamw": args.adamw, "param_grads": args.param_grads,
             "triton_launch": args.triton_launch, "weight_casts": args.weight_casts,
             "cudnn_benchmark": args.cudnn_benchmark,
             "notes": f"Scale {args.scale}; {natten_note()}; model rows: encoder bf16 autocast, policy on the decoder"
                      + (f"; CUDA graphs: {GRAPHS_DISPATCH_NOTE[args.graphs_dispatch]}" if args.compile_mode == CUDA_GRAPHS
                         else "")
                      + ("; eager and training rows: backends chosen by device time (--eager-dispatch device-time)"
                         if args.eager_dispatch == "device-time" else "") + "."}
    if args.scenes:
        try:
            extra["quality"], extra["quality_source"] = quality_rows(args, settings)
        except (Exception, KeyboardInterrupt) as error:  # noqa: BLE001 -- the timings are written either way
            extra["quality_error"] = one_line(error) or type(error).__name__
    if profiles:
        extra["profiles"] = profiles
    if parts:
        extra["parts"] = parts
    extra["ceilings"] = measured_ceilings
    extra["wall_s"] = time.perf_counter() - started
    path = harness.write_results(NAME, rows, device=device, extra=extra, out_dir=args.out)
    md = write_report(json.loads(path.read_text()), path)
    print(f"wrote {path} and {md} ({extra['wall_s']:.0f} s)")
    return path


def merge_results(paths: Sequence[pathlib.Path], out_dir: pathlib.Path | None) -> pathlib.Path:
    """One result from several runs on one card (a matrix too long for one sitting), with its markdown
    and plots. Rows keep the ``run`` they came from (the index into ``env["merged"]``), so that NAD is
    only ever compared with a ConvStack-L measured beside it; a case measured in several runs keeps
    every measurement."""
    if len(paths) < 2:
        raise SystemExit("--merge: give at least two result files")
    results = [json.loads(path.read_text()) for path in paths]
    cards = {result["env"]["card"] for result in results}
    if len(cards) > 1:
        raise SystemExit(f"--merge: the results come from different cards ({', '.join(sorted(cards))}); "
                         "ratios across cards mean nothing")
    envs = [dict(result["env"], file=path.name, compile_mode=result.get("compile_mode"))
            for path, result in zip(paths, results)]
    date = max(env["date"] for env in envs)
    merged = {
        "env": {**envs[-1], "date": date,
                "command": "python3 benchmarks/bench_decoder.py --merge " + " ".join(env["file"] for env in envs),
                "commit": ", ".join(dict.fromkeys(env["commit"] for env in envs)), "merged": envs},
        "notes": " ".join(dict.fromkeys(result.get("notes", "") for result in results)),
        "ceilings": results[-1].get("ceilings", {}),
        "rows": [dict(row, run=run, compile_mode=result.get("compile_mode", "default"))
                 for run, result in enumerate(results) for row in result["rows"]],
    }
    for key in ("quality", "profiles"):
        items = [dict(item, run=run) for run, result in enumerate(results) for item in result.get(key, [])]
        if items:
            merged[key] = items
    merged["quality_source"] = " / ".join(dict.fromkeys(r["quality_source"] for r in results if "quality_source" in r))
    out_dir = out_dir or paths[0].parent
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{NAME}_merged_{harness.slug(merged['env']['card'])}_{date}.json"
    if path in paths:
        raise SystemExit(f"--merge: {path} is one of the inputs; name another --out folder")
    path.write_text(json.dumps(merged, indent=1, default=str))
    write_report(merged, path)
    return path


def ceilings(device: torch.device, policies: Sequence[str]) -> dict:
    rates = {}
    for name in policies:
        for kind in ("matmul", "conv"):
            dtype, tf32 = POLICIES[name].rate_key(kind)
            label = "tf32" if tf32 else str(dtype).removeprefix("torch.")
            rates[f"{label}_tflops"] = harness.matmul_tflops(dtype, tf32, str(device))
    rates["copy_gbs"] = harness.copy_bandwidth_gbs(str(device))
    return rates


if __name__ == "__main__":
    main()
