"""Benchmark the general neighborhood attention (``surge_ops.na1d`` / ``na2d`` / ``na3d`` beyond the
plain 2-D case: stride, additional keys/values, ranks 1 and 3) on each backend that runs it.

Cases (``--cases``, default all): a 4096-token causal sequence with 8 additional tokens, a
64 x 64 x 32 volume, the NAD's 128^2 and 512^2 stages with stride 2 (the latter with 16
additional tokens). Variants: ``triton`` (the general Triton kernels, ``surge_ops/na/triton.py``),
``cuda`` (na2d's CUDA kernels with a stride, ``surge_ops/na2d/cuda.py``: the 128^2 stage; the other
cases are rows saying why not), ``natten`` (natten's fastest backend here; compiled flex attention where
natten has no compiled library), ``torch`` (the reference; only where it finishes in reasonable time).
A variant that cannot run a case itself is a skipped row with its reason (the op would fall back to
another backend, whose time is not the variant's). Each row has the
median wall time, the device time, the floor (bytes of q, k, v, the additional tokens, out and lse
once over the measured copy bandwidth, or the useful FLOPs 4 N (k^rank + n) D heads over the
matmul rate) and the error against the float64 reference (small cases) or the torch reference.

  python benchmarks/bench_na.py --dtypes bf16 --passes fwd fwd+bwd
  python benchmarks/bench_na.py --cases na1d-4096 --variants triton torch --device cpu   # a smoke run
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import warnings

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import surge_ops  # noqa: E402
from benchmarks import harness  # noqa: E402

# name: (spatial, kernel, stride, dilation, causal, heads, head_dim, additional tokens)
CASES = {
    "na1d-4096": ((4096,), 33, 1, 1, True, 4, 64, 8),
    "na3d-64x64x32": ((64, 64, 32), 3, 1, 1, False, 2, 32, 0),
    "na2d-128-stride-2": ((128, 128), 9, 2, 1, False, 4, 64, 0),
    "na2d-512-stride-2-additional-16": ((512, 512), 9, 2, 1, False, 1, 64, 16),
}
SMOKE_CASES = {"na1d-4096": ((64,), 5, 1, 1, True, 2, 16, 4), "na2d-128-stride-2": ((12, 10), 3, 2, 1, False, 2, 16, 0)}
VARIANTS = ("triton", "cuda", "natten", "torch")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
FUNCTIONS = {1: surge_ops.na1d, 2: surge_ops.na2d, 3: surge_ops.na3d}


def costs(spatial, kernel, heads, head_dim, extra, element: int, backward: bool):
    """(bytes once, useful FLOPs) of one call: q, k, v, out read/written once and the fp32 lse (and the
    additional tokens); 4 N (k^rank + n) D heads forward, 2.5x that more for the backward."""
    tokens = math.prod(spatial)
    window = kernel ** len(spatial) + extra
    bytes_moved = (4 * tokens + 2 * extra) * heads * head_dim * element + 4 * tokens * heads
    flops = 4 * tokens * window * head_dim * heads
    if backward:
        bytes_moved += (4 * tokens + 2 * extra) * heads * head_dim * element
        flops *= 3.5
    return bytes_moved, flops


def make_call(variant: str, rank: int, inputs, case, backward: bool):
    spatial, kernel, stride, dilation, causal, heads, head_dim, extra = case
    fn = FUNCTIONS[rank]
    q, k, v, ek, ev = inputs
    kwargs = dict(stride=stride, dilation=dilation, is_causal=causal, additional_keys=ek, additional_values=ev,
                  backend=variant)
    if variant == "natten" and q.dtype in (torch.bfloat16, torch.float16) and q.is_cuda:
        kwargs["torch_compile"] = True
    if not backward:
        def forward():
            with torch.no_grad():
                return fn(q, k, v, kernel, **kwargs)
        return forward
    leaves = [None if t is None else t.detach().requires_grad_() for t in inputs]
    grad = torch.randn_like(q)

    def step():
        q_, k_, v_, ek_, ev_ = leaves
        out = fn(q_, k_, v_, kernel, **{**kwargs, "additional_keys": ek_, "additional_values": ev_})
        return torch.autograd.grad(out, [t for t in leaves if t is not None], grad)

    return step


def unavailable(variant: str, rank: int) -> str | None:
    table = surge_ops.backends()[f"na{rank}d"]
    return table.get(variant, f"no {variant} backend")


def refusal(step) -> str | None:
    """Runs ``step`` once: the op's warning where the named backend cannot run the call and it falls
    back to another one (the backend's own reason is in it), else None."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        step()
    return next((str(w.message) for w in caught if "falling back" in str(w.message)), None)


def bench_case(name: str, case, dtype_name: str, pass_name: str, args, device) -> list[dict]:
    spatial, kernel, stride, dilation, causal, heads, head_dim, extra = case
    rank, dtype, backward = len(spatial), DTYPES[dtype_name], pass_name == "fwd+bwd"
    gen = torch.Generator(device).manual_seed(sum(spatial))
    randn = lambda *shape: torch.randn(*shape, generator=gen, device=device, dtype=dtype)  # noqa: E731
    inputs = (randn(1, *spatial, heads, head_dim), randn(1, *spatial, heads, head_dim),
              randn(1, *spatial, heads, head_dim),
              randn(1, extra, heads, head_dim) if extra else None, randn(1, extra, heads, head_dim) if extra else None)
    bytes_moved, flops = costs(spatial, kernel, heads, head_dim, extra, inputs[0].element_size(), backward)
    floor = harness.floor_ms(bytes_moved=bytes_moved, flops=flops, dtype=dtype, tf32=args.tf32, device=device)
    with torch.no_grad():
        reference = make_call("torch", rank, inputs, case, False)()
    base = {"case": name, "dtype": dtype_name, "pass": pass_name, "floor_ms": floor}
    rows = []
    for variant in args.variants:
        reason = unavailable(variant, rank)
        if reason is not None:
            rows.append({**base, "variant": variant, "skipped": reason})
            continue
        try:
            step = make_call(variant, rank, inputs, case, backward)
            reason = refusal(step)
            if reason is not None:
                rows.append({**base, "variant": variant, "skipped": reason})
                continue
            out = make_call(variant, rank, inputs, case, False)()
            ms = harness.time_ms(step, warmup=args.warmup, iters=args.iters, device=device)
            gpu_ms = harness.device_ms(step, device=device)
        except Exception as exc:  # noqa: BLE001 -- a failing variant is a row
            rows.append({**base, "variant": variant, "failed": f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"})
            continue
        error = ((out.double() - reference.double()).norm() / reference.double().norm()).item()
        rows.append({**base, "variant": variant, "ms": ms, "gpu_ms": gpu_ms, "x_floor": ms / floor,
                     "gpu_x_floor": gpu_ms / floor, "rel_err_vs_torch": error})
        print(f"  {name:>32} {dtype_name:>4} {pass_name:>7} {variant:>7}: {ms:9.4f} ms wall, {gpu_ms:9.4f} ms device "
              f"({gpu_ms / floor:6.2f}x floor {floor:.4f} ms), rel err {error:.1e}", flush=True)
    return rows


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=["triton", "natten"])
    parser.add_argument("--dtypes", nargs="+", choices=list(DTYPES), default=["bf16"])
    parser.add_argument("--passes", nargs="+", choices=["fwd", "fwd+bwd"], default=["fwd", "fwd+bwd"])
    harness.add_timing_arguments(parser, warmup=5, iters=20)  # on the CPU: small versions of the cases
    args = parser.parse_args(argv)
    if args.device is None:
        parser.error("no CUDA GPU here: pass --device cpu for a smoke run")
    return args


def main(argv=None) -> pathlib.Path:
    args = parse_args(argv)
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    cases = CASES if device.type == "cuda" else SMOKE_CASES
    rows = []
    try:
        for pass_name in args.passes:
            for dtype_name in args.dtypes:
                for name in args.cases:
                    if name in cases:
                        rows.extend(bench_case(name, cases[name], dtype_name, pass_name, args, device))
    except KeyboardInterrupt:
        print("interrupted: writing the rows measured so far", flush=True)
    path = harness.write_results("bench_na", rows, device=device,
                                 extra={"copy_bandwidth_gbs": harness.copy_bandwidth_gbs(device.type)},
                                 out_dir=args.out)
    print(harness.markdown_table(rows))
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
