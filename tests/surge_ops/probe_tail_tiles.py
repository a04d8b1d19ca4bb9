"""Which GPU tile of the proj_residual_mlp Triton kernels faults, one tile per process.

An illegal address poisons the CUDA context, so Triton's autotuner cannot survive a faulty candidate:
this script runs the forward and backward with each tile of the GPU's autotuning space on its own, in a
fresh process (CUDA_LAUNCH_BLOCKING=1), at a NAD stage shape, and prints one line per (tile, weights)
with the outcome: the float64 errors, or the error that ended the process.

    python tests/surge_ops/probe_tail_tiles.py                      # 512^2 x 64, bf16, both weight forms
    python tests/surge_ops/probe_tail_tiles.py --side 256 --width 128 --out results.md
    compute-sanitizer --tool memcheck python tests/surge_ops/probe_tail_tiles.py --only 3 --weights fp32-in-kernel

Weight forms: ``bf16`` (the weights stored in the compute dtype), ``fp32`` (fp32 weights, rounded on the
host by ``kernel_weights``, the backend's way) and ``fp32-in-kernel`` (fp32 weights handed to the
kernels as they are, which round each tile as they load it: the form that faulted on an H100 with
Triton 3.6 at 512^2 x 64).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import torch

WEIGHT_FORMS = ("bf16", "fp32", "fp32-in-kernel")


def run_one(side: int, width: int, tile_index: int, weights_form: str, device: str = "cuda") -> dict:
    """Forward + backward with one tile; the float64 relative errors of the output and each gradient.
    Sets the kernels' autotuning space (and, for ``fp32-in-kernel``, the backend's weight preparation)
    for the rest of the process."""
    from surge_ops.proj_residual_mlp import triton as tail_triton
    from surge_ops.proj_residual_mlp import triton_kernels as tk
    from surge_ops.proj_residual_mlp.reference import (
        BlockTailWeights, proj_residual_mlp_reference, proj_residual_mlp_reference_backward,
    )

    tile = tk.gpu_configs(width, 4 * width)[tile_index]
    for kernel in (tk.proj_residual_mlp_fwd, tk.proj_residual_mlp_bwd_rows):
        kernel.configs = [tile]
    if weights_form == "fp32-in-kernel":
        tail_triton.kernel_weights = lambda weights, compute_dtype: [t.contiguous() for t in weights]
    C, hidden, dtype = width, 4 * width, torch.bfloat16
    shapes = [(C, C), (C,), (hidden, C), (hidden,), (C, hidden), (C,)]
    weights = BlockTailWeights(*(torch.randn(s, device=device) * s[-1] ** -0.5 for s in shapes))
    if weights_form == "bf16":
        weights = weights.to(dtype)
    attn, x, grad_out = (torch.randn(1, side, side, C, device=device, dtype=dtype) for _ in range(3))
    out = tail_triton.BACKEND.forward(attn, x, weights, dtype)
    grads = tail_triton.BACKEND.backward(grad_out, attn, x, weights, dtype)
    if device == "cuda":
        torch.cuda.synchronize()
    w64 = weights.to(torch.float64)
    want = proj_residual_mlp_reference(attn.double(), x.double(), w64, torch.float64)
    want_grads = proj_residual_mlp_reference_backward(grad_out.double(), attn.double(), x.double(), w64,
                                                      torch.float64)
    errors = {"out": rel_err(out, want)}
    errors.update({name: rel_err(g, w) for name, g, w in zip(["attn", "x", *BlockTailWeights._fields], grads,
                                                              want_grads)})
    return errors


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float((a - b).norm() / b.norm())


def describe(tile) -> str:
    kw = tile.kwargs
    return f"M{kw['BLOCK_M']} H{kw['BLOCK_H']} K{kw['BLOCK_K']} w{tile.num_warps} s{tile.num_stages}"


def probe(args, tile_index: int, weights_form: str) -> dict:
    """Runs one (tile, weights) case in a child process; its outcome as a table row."""
    command = [sys.executable, __file__, "--child", str(tile_index), "--weights", weights_form,
               "--side", str(args.side), "--width", str(args.width)]
    env = dict(os.environ, CUDA_LAUNCH_BLOCKING="1")
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=args.timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"outcome": f"timed out after {args.timeout} s"}
    if done.returncode == 0:
        errors = json.loads(done.stdout.strip().splitlines()[-1])
        return {"outcome": "ok", "max_rel_err": max(errors.values()), **errors}
    last = [line for line in done.stderr.strip().splitlines() if line.strip()][-1:] or [f"exit {done.returncode}"]
    return {"outcome": f"failed: {last[0][:160]}"}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--side", type=int, default=512, help="token-map side (default 512, the NAD's stage 5)")
    parser.add_argument("--width", type=int, default=64, choices=(16, 32, 64, 128, 256),
                        help="channels C; the hidden is 4 C (default 64)")
    parser.add_argument("--weights", nargs="+", choices=WEIGHT_FORMS, default=list(WEIGHT_FORMS),
                        help="weight forms to try (default: all three)")
    parser.add_argument("--only", type=int, nargs="+", help="tile indices to try (default: every tile)")
    parser.add_argument("--timeout", type=int, default=120, help="seconds per case (default 120)")
    parser.add_argument("--out", help="also write the table to this markdown file")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        raise SystemExit("probe_tail_tiles: needs a CUDA GPU")
    if args.child is not None:
        print(json.dumps(run_one(args.side, args.width, args.child, args.weights[0])))
        return 0
    from surge_ops.proj_residual_mlp import triton_kernels as tk

    tiles = tk.gpu_configs(args.width, 4 * args.width)
    lines = [f"# proj_residual_mlp tiles at {args.side}^2 x {args.width}, bf16 compute, "
             f"{torch.cuda.get_device_name()}", "",
             "| tile | weights | outcome | max rel err vs float64 |", "| --- | --- | --- | --- |"]
    print("\n".join(lines), flush=True)
    failed = 0
    for index in args.only if args.only is not None else range(len(tiles)):
        for form in args.weights:
            row = probe(args, index, form)
            failed += row["outcome"] != "ok"
            err = f"{row['max_rel_err']:.2e}" if "max_rel_err" in row else ""
            lines.append(f"| {index}: {describe(tiles[index])} | {form} | {row['outcome']} | {err} |")
            print(lines[-1], flush=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write("\n".join(lines) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
