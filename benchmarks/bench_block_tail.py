"""Forward (and forward + backward) time of the NAD block's tail -- proj, residual, MLP, residual --
fused and unfused.

At the large NAD stages a block's token-wise Linear layers are bound by memory traffic: the eager
chain (``x + proj(a)``, then ``y + fc2(relu(fc1(y)))``: six kernels) moves 26 C elements per
token, the fused ``surge_ops.proj_residual_mlp`` 3 C (attn and x read, out written) plus its weights.
Variants:

* ``chain``: the eager module chain (cuBLAS Linears, elementwise kernels), what the NAD runs today;
* ``compile``: that chain under ``torch.compile`` (the paper's protocol; inductor fuses the
  elementwise work into the matmuls' neighbours but keeps the hidden in memory);
* ``triton``: the fused kernel (``backend="triton"``);
* ``torch``: the op's reference backend (the chain again, through the op's dispatch).

Shapes are the stages of a 512 x 512 NAD where the fused kernel applies (64 channels at 512^2, 128 at
256^2, 256 at 128^2; hidden 4 C), batch 1. Each row gives the floors: ``bytes_floor_ms`` (3 C
elements per token + weights, once, over the measured copy bandwidth), ``flops_floor_ms``
(``18 M C^2`` over the measured matmul rate of the dtype; three times that forward + backward) and
``floor_ms``, their maximum; and the chain's bytes floor (``chain_bytes_floor_ms``), the best that the
six unfused kernels (and their autograd) can do. ``costs`` has the byte counts.

Examples:
  python benchmarks/bench_block_tail.py                        # bf16, the three stages, fwd and fwd+bwd
  python benchmarks/bench_block_tail.py --dtypes bf16 fp32 --tf32 --iters 100
  python benchmarks/bench_block_tail.py --device cpu --stages 16x16 --variants chain torch triton
Writes benchmarks/results/block_tail_<card>_<date>.json (and .md) and prints the table.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch
from torch import nn

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from benchmarks import harness  # noqa: E402
import surge_ops  # noqa: E402

VARIANTS = ("chain", "compile", "triton", "torch")
DTYPES = harness.OP_DTYPES
STAGES = {"512^2x64": (512, 64), "256^2x128": (256, 128), "128^2x256": (128, 256)}


class BlockTail(nn.Module):
    """proj + residual + ReLU MLP + residual, as NADBlock's modules run them."""

    def __init__(self, width: int, mlp_ratio: int = 4):
        super().__init__()
        self.proj = nn.Linear(width, width)
        self.fc1 = nn.Linear(width, mlp_ratio * width)
        self.fc2 = nn.Linear(mlp_ratio * width, width)

    def forward(self, attn, x):
        y = x + self.proj(attn)
        return y + self.fc2(torch.relu(self.fc1(y)))

    def weights(self):
        return (self.proj.weight, self.proj.bias, self.fc1.weight, self.fc1.bias, self.fc2.weight, self.fc2.bias)


def variant_fn(variant: str, module: BlockTail):
    if variant == "chain":
        return module
    if variant == "compile":
        return torch.compile(module, dynamic=False)
    return lambda attn, x: surge_ops.proj_residual_mlp(attn, x, *module.weights(), backend=variant)


def unavailable(variant: str, device: torch.device) -> str | None:
    if variant == "compile" and device.type != "cuda":
        return "torch.compile is timed on GPUs only"
    if variant in ("triton", "torch"):
        return surge_ops.backends()["proj_residual_mlp"][variant]
    return None


def costs(side: int, width: int, element: int, batch: int, backward: bool = False) -> dict[str, float]:
    """Bytes and FLOPs of the floors. Forward: attn and x read, out written (3 C a token); the chain's
    six kernels move 26 C. Forward + backward: also g, attn and x read and d attn, d x written
    (8 C in all), three times the forward's FLOPs (the chain's autograd: 26 C + about 40 C)."""
    tokens = batch * side * side
    hidden = 4 * width
    weights = width * width + 2 * hidden * width + hidden + 2 * width
    # eager: proj (a in, p out), add (x, p in, y out), fc1 (y in, z out), relu (z in, h out),
    # fc2 (h in, m out), add (y, m in, out out): in elements per token
    chain = (2 * width) + (3 * width) + (width + hidden) + (2 * hidden) + (hidden + width) + (3 * width)
    fused = 3 * width
    flops = 2 * tokens * width * (width + 2 * hidden)
    if backward:
        fused, chain, flops, weights = 8 * width, chain + 10 * hidden, 3 * flops, 2 * weights
    return {"bytes": (fused * tokens + weights) * element, "chain_bytes": (chain * tokens + weights) * element,
            "flops": flops}


def make_step(fn, attn, x, params, backward: bool):
    """One timed call: the forward (no autograd), or forward + backward to every input and weight."""
    if not backward:
        def forward():
            with torch.no_grad():
                return fn(attn, x)
        return forward
    leaves = [attn.detach().requires_grad_(), x.detach().requires_grad_(), *params]
    grad = torch.randn_like(x)
    return lambda: torch.autograd.grad(fn(*leaves[:2]), leaves, grad)


def bench_stage(side: int, width: int, dtype_name: str, pass_name: str, args, device: torch.device) -> list[dict]:
    dtype = DTYPES[dtype_name]
    backward = pass_name == "fwd+bwd"
    torch.manual_seed(side + width)
    module = BlockTail(width).to(device=device, dtype=dtype).train(backward)
    attn, x = (torch.randn(args.batch, side, side, width, device=device, dtype=dtype) for _ in range(2))
    cost = costs(side, width, attn.element_size(), args.batch, backward)
    floors = {"bytes_floor_ms": harness.floor_ms(bytes_moved=cost["bytes"], device=device),
              "chain_bytes_floor_ms": harness.floor_ms(bytes_moved=cost["chain_bytes"], device=device),
              "flops_floor_ms": harness.floor_ms(flops=cost["flops"], dtype=dtype, tf32=args.tf32, device=device)}
    floor = max(floors["bytes_floor_ms"], floors["flops_floor_ms"])
    with torch.no_grad():
        reference = module(attn, x)

    def prepare(variant):
        fn = variant_fn(variant, module)
        with torch.no_grad():
            out = fn(attn, x)
        return out, make_step(fn, attn, x, list(module.parameters()), backward)

    base = {"stage": f"{side}^2x{width}", "dtype": dtype_name, "tf32": args.tf32, "pass": pass_name, **floors,
            "floor_ms": floor}
    return harness.time_variants(base, args, device, prepare, unavailable, reference, floor)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    harness.add_stage_arguments(parser, STAGES, VARIANTS, list(VARIANTS))
    args = parser.parse_args(argv)
    if args.device is None:
        parser.error("no CUDA GPU here: pass --device cpu for a smoke run")
    return args


def main(argv=None) -> pathlib.Path:
    return harness.run_stages("block_tail", "proj_residual_mlp forward", parse_args(argv), bench_stage)


if __name__ == "__main__":
    main()
