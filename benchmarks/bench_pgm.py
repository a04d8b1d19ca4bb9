"""Forward + backward time of ``surge_ops.pgm_loss`` per backend, beside the memory floor.

Variants: ``eager`` (the torch reference under autograd), ``compile`` (the same under torch.compile),
``triton`` and ``cuda`` (the fused kernels: loss and gradient in one pass, the backward pass scales the
saved gradient). The floor is every byte the loss must touch once -- pred, gt, valid (and edge_mask)
read, the gradient written -- over the card's measured copy bandwidth. Autograd adds one more read and
write of the gradient (scaling by the incoming gradient), reported as ``autograd_floor_ms``.

Examples:
  python benchmarks/bench_pgm.py                       # B=8 512x512 and B=1 1024x1024, fp32, edge mask
  python benchmarks/bench_pgm.py --shapes 4x256x320 --dtype bf16 --no-edge
  python benchmarks/bench_pgm.py --variants eager,cuda --iters 100
Writes benchmarks/results/pgm_<card>_<date>.json (and .md) and prints the table.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from benchmarks import harness  # noqa: E402
import surge_ops  # noqa: E402

VARIANTS = ("eager", "compile", "triton", "cuda")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def parse_shape(text: str) -> tuple[int, int, int]:
    try:
        b, h, w = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"shape must look like BxHxW (e.g. 8x512x512), got {text!r}") from None
    return b, h, w


def make_inputs(shape, dtype, with_edge: bool, device="cuda"):
    B, H, W = shape
    gen = torch.Generator(device=device).manual_seed(0)
    # Smooth depth with one occlusion step per sample (a foreground block at half the depth), so the
    # edge mask removes a thin outline, as on real scenes, rather than (with i.i.d. depth) every pair.
    rows = torch.linspace(0, 1, H, device=device)[:, None]
    cols = torch.linspace(0, 1, W, device=device)[None, :]
    phase = 6.28 * torch.rand(B, 1, 1, device=device, generator=gen)
    z = 2.0 + 0.5 * torch.sin(3 * rows + 2 * cols + phase)
    foreground = (rows > 0.25) & (rows < 0.6) & (cols > 0.3) & (cols < 0.7)
    z = torch.where(foreground, 0.5 * z, z)
    gt = torch.cat([torch.randn(B, H, W, 2, device=device, generator=gen) * z[..., None], z[..., None]], -1)
    pred = (gt * (1 + 0.1 * torch.randn(B, H, W, 3, device=device, generator=gen))).to(dtype)
    valid = torch.rand(B, H, W, device=device, generator=gen) > 0.1
    edge = surge_ops.occlusion_edges(gt, valid) if with_edge else None
    return pred.requires_grad_(), gt.to(dtype), valid, edge


def step_fn(variant: str, pred, gt, valid, edge):
    """One forward + backward; returns the callable that the harness times."""
    backend = "torch" if variant in ("eager", "compile") else variant

    def loss_and_grad(p):
        loss = surge_ops.pgm_loss(p, gt, valid, edge, backend=backend)
        return torch.autograd.grad(loss, p)[0]

    fn = torch.compile(loss_and_grad) if variant == "compile" else loss_and_grad
    return lambda: fn(pred)


def unavailable(variant: str) -> str | None:
    if variant in ("eager", "compile"):
        return None
    return surge_ops.backends()["pgm"][variant]


def floor_bytes(shape, dtype, with_edge: bool) -> tuple[float, float]:
    """(bytes each input read + gradient written once, the same + autograd's scaling of the gradient)."""
    pixels = shape[0] * shape[1] * shape[2]
    point = 3 * torch.finfo(dtype).bits // 8
    once = pixels * (2 * point + 1 + (1 if with_edge else 0) + point)
    return once, once + 2 * pixels * point


def bench_shape(shape, args) -> list[dict]:
    dtype = DTYPES[args.dtype]
    pred, gt, valid, edge = make_inputs(shape, dtype, not args.no_edge)
    once, with_scale = floor_bytes(shape, dtype, not args.no_edge)
    floor = harness.floor_ms(bytes_moved=once)
    autograd_floor = harness.floor_ms(bytes_moved=with_scale)
    rows, eager_ms = [], None
    for variant in args.variants:
        row = {"shape": "x".join(map(str, shape)), "dtype": args.dtype, "edge_mask": not args.no_edge,
               "variant": variant, "floor_ms": floor, "autograd_floor_ms": autograd_floor}
        reason = unavailable(variant)
        if reason is not None:
            rows.append({**row, "skipped": reason})
            continue
        step = step_fn(variant, pred, gt, valid, edge)
        ms = harness.time_ms(step, warmup=args.warmup, iters=args.iters)
        eager_ms = ms if variant == "eager" else eager_ms
        row.update(ms=ms, achieved_over_floor=ms / floor, achieved_over_autograd_floor=ms / autograd_floor,
                   speedup_vs_eager=(eager_ms / ms) if eager_ms else None,
                   peak_mib=harness.peak_memory_mib(step))
        print(f"  {row['shape']:>12} {variant:>8}: {ms:8.3f} ms  ({ms / floor:5.2f}x floor)", flush=True)
        if args.profile:
            row["profile"] = harness.profile_step(step)
            print(f"    host {row['profile']['host_ms_per_call']:.3f} ms a call (profiled); device kernels:")
            for k in row["profile"]["kernels"]:
                print(f"      {k['ms_per_call']:8.4f} ms  {k['calls']:4d}x  {k['kernel'][:90]}")
        rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", type=lambda s: [parse_shape(x) for x in s.split(",")],
                        default=[(8, 512, 512), (1, 1024, 1024)], help="comma-separated BxHxW (default: %(default)s)")
    parser.add_argument("--variants", type=lambda s: s.split(","), default=list(VARIANTS),
                        help=f"comma-separated subset of {','.join(VARIANTS)} (default: all)")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="fp32", help="point map dtype (default: fp32)")
    parser.add_argument("--no-edge", action="store_true", help="time without an edge mask")
    parser.add_argument("--warmup", type=int, default=10, help="untimed calls first (default: 10)")
    parser.add_argument("--iters", type=int, default=50, help="timed calls; the median is reported (default: 50)")
    parser.add_argument("--profile", action="store_true",
                        help="also profile each variant: host time a call and its top device kernels (torch profiler)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="results folder (default: benchmarks/results)")
    args = parser.parse_args(argv)
    bad = [v for v in args.variants if v not in VARIANTS]
    if bad:
        parser.error(f"unknown variants {bad}; choose from {VARIANTS}")
    if not torch.cuda.is_available():
        parser.error("needs a CUDA GPU (the floors and timings are for the card)")
    print(f"pgm_loss forward+backward on {harness.card_name()}, copy bandwidth "
          f"{harness.copy_bandwidth_gbs():.0f} GB/s", flush=True)
    rows, interrupted = [], False
    try:
        for shape in args.shapes:
            rows.extend(bench_shape(shape, args))
    except KeyboardInterrupt:  # e.g. `timeout -s INT`: keep the shapes measured so far
        interrupted = True
        print("interrupted: writing the rows measured so far", flush=True)
    extra = {"copy_bandwidth_gbs": harness.copy_bandwidth_gbs(), "interrupted": interrupted}
    path = harness.write_results("pgm", rows, extra=extra, out_dir=args.out)
    print(harness.markdown_table([{k: v for k, v in row.items() if k != "profile"} for row in rows]))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
