"""Column sums of 16-bit gradients into fp32: the bias gradients of NAD's backward, each way torch offers.

A bias's gradient is its output gradient summed over the tokens: ``d_out.sum(0, dtype=torch.float32)``
on a ``[tokens, channels]`` bf16 tensor, a reduction over the long axis with few outputs. A bf16
training step of the NAD at 512 x 512 makes 21 of them in its fused blocks' backward (qkv, proj, fc1,
fc2 at the 512^2 and 256^2 stages) and 49 more in the per-op blocks (autograd's, bf16 out); the step's
profile (``bench_decoder.py --profile``) showed the fp32-out ones at about 75 us each, several times
their bytes over the copy bandwidth. Ways:

* ``sum``: ``t.sum(0, dtype=torch.float32)``, what the backward runs today;
* ``chunked``: ``t.view(chunks, rows, N).sum(1, dtype=torch.float32).sum(0)``, the long axis split so
  that the first pass has many independent outputs (``--chunk-rows``);
* ``mm``: ``torch.mm(ones[1, M], t, out_dtype=torch.float32)``, cuBLAS with fp32 accumulation and an
  fp32 result (CUDA, 16-bit inputs only);
* ``mm-16bit``: ``ones[1, M] @ t``, the same GEMM with a 16-bit result, as autograd's bf16 bias
  gradients are (for scale; it rounds the sum to bf16).

Each row: device time (summed kernel time of one call), the floor (the tensor read once over the
measured copy bandwidth), and the relative error against the float64 sum.

Examples:
  python benchmarks/bench_bias_grads.py
  python benchmarks/bench_bias_grads.py --device cpu --shapes 4096x64 --ways sum chunked
Writes benchmarks/results/bias_grads_<card>_<date>.json (and .md) and prints the table.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Callable

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from benchmarks import harness  # noqa: E402

# [tokens, channels] of the fused blocks' bias gradients at 512 x 512 (qkv, proj / fc2, fc1), then the
# per-op 128^2 stage's
SHAPES = ("262144x192", "262144x64", "262144x256", "65536x384", "65536x128", "65536x512", "16384x768", "16384x1024")
DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def column_sum_ways(chunk_rows: int) -> dict[str, Callable[[torch.Tensor], torch.Tensor]]:
    def chunked(t):
        rows = t.shape[0]
        if rows % chunk_rows:
            return t.sum(0, dtype=torch.float32)
        return t.view(rows // chunk_rows, chunk_rows, t.shape[1]).sum(1, dtype=torch.float32).sum(0)

    def mm(t):
        return torch.mm(t.new_ones(1, t.shape[0]), t, out_dtype=torch.float32)[0]

    def mm_16bit(t):
        return (t.new_ones(1, t.shape[0]) @ t)[0]

    return {"sum": lambda t: t.sum(0, dtype=torch.float32), "chunked": chunked, "mm": mm, "mm-16bit": mm_16bit}


def parse_shape(text: str) -> tuple[int, int]:
    try:
        rows, cols = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"shape {text!r} is not ROWSxCOLUMNS, e.g. 262144x192") from None
    if rows < 1 or cols < 1:
        raise argparse.ArgumentTypeError(f"shape {text!r} must have positive sizes")
    return rows, cols


def unavailable(way: str, device: torch.device, dtype: torch.dtype) -> str | None:
    if way == "mm":
        if device.type != "cuda":
            return "torch.mm(..., out_dtype=float32) runs on CUDA only"
        try:
            torch.mm(torch.ones(1, 8, dtype=dtype, device=device), torch.ones(8, 8, dtype=dtype, device=device),
                     out_dtype=torch.float32)
        except (RuntimeError, TypeError, NotImplementedError) as error:
            return f"torch.mm(..., out_dtype=float32) is not available here: {str(error).splitlines()[0]}"
    return None


def measure(shape, dtype_name: str, way: str, fn, device: torch.device, iters: int) -> dict:
    dtype = DTYPES[dtype_name]
    rows, cols = shape
    row = {"shape": f"{rows}x{cols}", "dtype": dtype_name, "way": way}
    reason = unavailable(way, device, dtype)
    if reason:
        return {**row, "skipped": reason}
    t = torch.randn(rows, cols, device=device).to(dtype)
    exact = t.double().sum(0)
    got = fn(t)
    row["rel_err"] = ((got.double() - exact).norm() / exact.norm()).item()
    row["out_dtype"] = str(got.dtype).removeprefix("torch.")
    if device.type == "cuda":
        row["device_ms"] = harness.device_ms(lambda: fn(t), calls=iters, device=device)
        row["floor_ms"] = harness.floor_ms(bytes_moved=t.numel() * t.element_size(), device=device.type)
        row["x_floor"] = row["device_ms"] / row["floor_ms"]
    else:
        row["host_ms"] = harness.time_ms(lambda: fn(t), warmup=1, iters=iters, device=device)
    return row


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--shapes", nargs="+", type=parse_shape, default=[parse_shape(s) for s in SHAPES],
                        help=f"TOKENSxCHANNELS gradients (default: {' '.join(SHAPES)})")
    parser.add_argument("--dtypes", nargs="+", choices=list(DTYPES), default=["bf16"])
    parser.add_argument("--ways", nargs="+", choices=list(column_sum_ways(1)), default=list(column_sum_ways(1)))
    parser.add_argument("--chunk-rows", type=int, default=1024, help="chunked: rows a first-pass sum covers")
    parser.add_argument("--iters", type=int, default=20, help="profiled calls (device time) or timed calls (CPU)")
    parser.add_argument("--out", default=None, help="results folder (default: benchmarks/results)")
    args = parser.parse_args(argv)
    if args.chunk_rows < 1:
        parser.error(f"--chunk-rows must be >= 1, got {args.chunk_rows}")
    return args


def main(argv=None) -> pathlib.Path:
    args = parse_args(argv)
    device = torch.device(args.device)
    ways = column_sum_ways(args.chunk_rows)
    rows = []
    for shape in args.shapes:
        for dtype_name in args.dtypes:
            for way in args.ways:
                rows.append(measure(shape, dtype_name, way, ways[way], device, args.iters))
                print(harness.markdown_table([rows[-1]]).splitlines()[-1], flush=True)
    path = harness.write_results("bias_grads", rows, device=device, out_dir=args.out,
                                 extra={"chunk_rows": args.chunk_rows})
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
