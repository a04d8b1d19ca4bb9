"""Forward (and forward + backward) time of one whole NAD block -- qkv, QK-LayerNorm, RoPE,
neighborhood attention, proj, residual, MLP, residual -- fused into one kernel and not.

Variants:

* ``chain``: the released block's module chain as NAD ran it before the fused block: cuBLAS qkv
  Linear, the fused attention core ``na2d_qknorm_rope`` (fastest backend), cuBLAS proj and MLP,
  elementwise ReLU and residual adds;
* ``compile``: that chain under ``torch.compile`` (the paper's protocol);
* ``triton``: ``surge_ops.nad_block(backend="triton")``: a row kernel writes every token's normalised,
  rotated k and v once, and one kernel runs the rest of the block on them (version 1, the key/value
  halo recomputed from x in one kernel, lost at every stage and is gone: docs/kernels.md);
* ``triton-tma``: the same block kernel with the key/value halo fetched in bands by the tensor memory
  accelerator for the tensor cores (Hopper, dilation 1);
* ``split``: ``nad_block(backend="split")``: qkv Linear + ``na2d_qknorm_rope`` + ``proj_residual_mlp``;
* ``torch``: the op's reference backend (CPU smoke runs only; O(N k^2) gathers on a GPU are slow).

Shapes are the five stages of a 512 x 512 NAD (32^2 x 1024 ... 512^2 x 64, head dim 64, k = 9,
MLP ratio 4), batch 1. Each row gives the fused kernel's floors: ``bytes_floor_ms`` (x read once,
the output written once, the weights once, over the measured copy bandwidth), ``flops_floor_ms``
(the block's FLOPs including the key/value halo an ideal one-kernel block recomputes, over the
measured matmul rate of the dtype; ``costs`` has the counts) and ``floor_ms``, their maximum. Forward + backward rows
recompute the block in the backward: their floor counts two forwards and the backward's 2x.

Examples:
  python benchmarks/bench_nad_block.py                           # bf16, all five stages, fwd and fwd+bwd
  python benchmarks/bench_nad_block.py --dtypes fp32 --tf32 --stages 512x64 256x128
  python benchmarks/bench_nad_block.py --device cpu --stages 16x32 --variants chain split torch triton
Writes benchmarks/results/nad_block_<card>_<date>.json (and .md) and prints the table.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from benchmarks import harness  # noqa: E402
from benchmarks.roofline import fused_block_cost  # noqa: E402
import surge_ops  # noqa: E402
from surge.models.nad import DEFAULT_ROPE_TEMPERATURE_SCALE, NADBlock, effective_rope_temperature  # noqa: E402

VARIANTS = ("chain", "compile", "triton", "triton-tma", "split", "torch")
DTYPES = harness.OP_DTYPES
STAGES = {"32^2x1024": (32, 1024), "64^2x512": (64, 512), "128^2x256": (128, 256), "256^2x128": (256, 128),
          "512^2x64": (512, 64)}
HEAD_DIM, KERNEL = 64, 9


def make_block(width: int, head_dim: int, kernel: int) -> NADBlock:
    temperature = effective_rope_temperature(kernel, 1, DEFAULT_ROPE_TEMPERATURE_SCALE)
    block = NADBlock(width, num_heads=max(1, width // head_dim), qk_norm=True, kernel_size=kernel,
                     rope_temperature=temperature)
    with torch.no_grad():  # LayerNorm parameters away from their identity init, so they matter
        for norm in (block.attn.q_norm, block.attn.k_norm):
            norm.weight.add_(0.1 * torch.randn_like(norm.weight))
            norm.bias.add_(0.1 * torch.randn_like(norm.bias))
    return block


def variant_fn(variant: str, block: NADBlock):
    """``block`` runs the module chain (its fused block switched off); the op's backends share its parameters."""
    if variant == "chain":
        return block
    if variant == "compile":
        return torch.compile(block, dynamic=False)
    return lambda x: surge_ops.nad_block(x, block.block_weights(), backend=variant, **block.block_arguments())


def unavailable(variant: str, device: torch.device) -> str | None:
    if variant == "compile" and device.type != "cuda":
        return "torch.compile is timed on GPUs only"
    if variant in ("triton", "triton-tma", "split", "torch"):
        return surge_ops.backends()["nad_block"][variant]
    return None


def make_step(fn, x, params, backward: bool):
    """One timed call: the forward (no autograd), or forward + backward to x and every weight."""
    if not backward:
        def forward():
            with torch.no_grad():
                return fn(x)
        return forward
    leaf = x.detach().requires_grad_()
    grad = torch.randn_like(x)
    return lambda: torch.autograd.grad(fn(leaf), [leaf, *params], grad)


def bench_stage(side: int, width: int, dtype_name: str, pass_name: str, args, device: torch.device) -> list[dict]:
    dtype = DTYPES[dtype_name]
    backward = pass_name == "fwd+bwd"
    torch.manual_seed(side + width)
    block = make_block(width, args.head_dim, args.kernel).to(device=device, dtype=dtype).train(backward)
    x = torch.randn(args.batch, side, side, width, device=device, dtype=dtype)
    cost = fused_block_cost(side, width, args.head_dim, args.kernel, x.element_size(), args.batch, backward)
    floors = {"bytes_floor_ms": harness.floor_ms(bytes_moved=cost["bytes"], device=device),
              "flops_floor_ms": harness.floor_ms(flops=cost["flops"], dtype=dtype, tf32=args.tf32, device=device)}
    floor = max(floors.values())
    block.set_fused_block(False)
    with torch.no_grad():
        reference = block(x)

    def prepare(variant):
        fn = variant_fn(variant, block)
        with torch.no_grad():
            out = fn(x)
        return out, make_step(fn, x, list(block.parameters()), backward)

    base = {"stage": f"{side}^2x{width}", "dtype": dtype_name, "tf32": args.tf32, "pass": pass_name, **floors,
            "floor_ms": floor}
    return harness.time_variants(base, args, device, prepare, unavailable, reference, floor)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    harness.add_stage_arguments(parser, STAGES, VARIANTS, ["chain", "compile", "triton", "split"])
    parser.add_argument("--head-dim", type=int, default=HEAD_DIM, help="head dim (heads = width / head dim)")
    parser.add_argument("--kernel", type=int, default=KERNEL, help="neighbourhood size k (k x k)")
    args = parser.parse_args(argv)
    if args.device is None:
        parser.error("no CUDA GPU here: pass --device cpu for a smoke run")
    return args


def main(argv=None) -> pathlib.Path:
    return harness.run_stages("nad_block", "nad_block", parse_args(argv), bench_stage)


if __name__ == "__main__":
    main()
