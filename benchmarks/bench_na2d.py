"""Benchmark ``surge_ops.na2d`` and the fused ``na2d_qknorm_rope`` at the NAD decoder's stage shapes.

For every stage of a 512 x 512 image (token maps 32^2 x 16 heads ... 512^2 x 1 head, head dim 64,
kernel 9) and every dtype, times the forward pass and forward + backward of each na2d
implementation -- ``triton`` and ``cuda`` (when built) through the public op, ``triton-kernels`` and
``cuda-kernels`` (the backend's forward/backward called directly, to separate kernel time from the
host time of the public op; ``cuda-packed-kernels`` on q, k, v that are strided slots of one packed
tensor, as in the NAD; ``triton-tma-kernels`` and ``triton-gather-kernels`` the Triton forward with
its Hopper TMA main loop or its pointer-gather one named, ``--tma-tiles`` adding one row per autotuning
tile of the TMA loop), the torch ``reference``, ``natten`` (its
fastest backend on this machine, compiled flex attention where natten has no compiled library) and
torch ``flex`` attention with a neighbourhood block mask under ``torch.compile``, and ``autograd-only``
(no attention: ``q + k + v``, whose fwd+bwd row is autograd's own cost per call) -- and the fused
core (QK-LayerNorm + RoPE + na2d) against the unfused chain (F.layer_norm + RoPE + natten.na2d);
``fused-<backend>-kernels`` rows call the fused backend's forward/backward directly (``fused-triton-tma-kernels``:
a LayerNorm + RoPE row pass, then the TMA main loop). (The CUDA core's losing variants and their rows,
``fused-cuda-staged/-key-prepass/-warp-rows-kernels`` beside ``-prepass``/``-group-rows``, were deleted
on 2026-12-24; their numbers stay in docs/kernels.md and benchmarks/results/.)

Each row has the median time, the floor (max of bytes-once / measured copy bandwidth and
FLOPs / measured matmul rate for the dtype; FLOPs = 4 N k^2 D heads forward, 14 N k^2 D heads
forward + backward) and time / floor. fp32 runs with TF32 off (``fp32-strict``) unless --tf32.

Examples:
  python benchmarks/bench_na2d.py                          # everything, JSON + markdown in results/
  python benchmarks/bench_na2d.py --stages 128 512 --dtypes bf16 --impls triton natten
  python benchmarks/bench_na2d.py --no-fused --passes fwd
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import surge_ops  # noqa: E402
from benchmarks import harness  # noqa: E402
from surge_ops.na2d.reference import axis_window  # noqa: E402
from surge_ops.qknorm_rope.rope import apply_rope, rope_tables, rope_temperature  # noqa: E402

# (token-map side, heads) of the NAD attention stages for a 512 x 512 image.
NAD_STAGES = {32: 16, 64: 8, 128: 4, 256: 2, 512: 1}
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
NA2D_IMPLS = ("triton", "triton-kernels", "triton-tma-kernels", "triton-tma-packed-kernels", "triton-gather-kernels",
              "cuda", "cuda-kernels", "cuda-packed-kernels", "reference", "natten", "flex", "autograd-only")
MAIN_LOOPS = ("tma", "gather")  # triton-<main loop>-kernels: surge_ops.na2d.triton.forward(..., main_loop=...)
PACKED = "-packed"  # q, k, v as the strided slots of one [B, X, Y, 3, H, D] tensor, as the NAD's Linear makes them
FUSED_IMPLS = ("fused-triton", "fused-cuda", "fused-triton-kernels", "fused-triton-tma-kernels", "fused-cuda-kernels",
               "unfused-natten")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stages", type=int, nargs="+", default=list(NAD_STAGES), choices=list(NAD_STAGES),
                        help="token-map sides to run (heads follow the NAD: 32->16 ... 512->1)")
    parser.add_argument("--dtypes", nargs="+", default=list(DTYPES), choices=list(DTYPES))
    parser.add_argument("--impls", nargs="+", default=list(NA2D_IMPLS + FUSED_IMPLS),
                        choices=list(NA2D_IMPLS + FUSED_IMPLS), help="implementations to time")
    parser.add_argument("--passes", nargs="+", default=["fwd", "fwd+bwd"], choices=["fwd", "fwd+bwd"],
                        help="na2d passes to time (--fused-passes for the fused core)")
    parser.add_argument("--fused-passes", nargs="+", choices=["fwd", "fwd+bwd"], default=["fwd+bwd"],
                        help="passes of the fused-core comparison (its target is forward + backward)")
    parser.add_argument("--no-fused", action="store_true", help="skip the na2d_qknorm_rope comparison")
    parser.add_argument("--kernel-size", type=int, default=9)
    parser.add_argument("--head-dim", type=int, default=64)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--tf32", action="store_true", help="allow TF32 for fp32 matmuls (policy 'tf32')")
    parser.add_argument("--tma-tiles", action="store_true",
                        help="time triton-tma-kernels once per autotuning tile too (rows 'triton-tma-kernels[tile]')")
    parser.add_argument("--iters", type=int, default=30, help="timed repetitions per row (median reported)")
    parser.add_argument("--profile-host", action="store_true",
                        help="also record each row's top host-side operations (torch profiler), to see where "
                             "the wall time beyond gpu_ms goes")
    parser.add_argument("--profile-kernels", action="store_true",
                        help="also record each row's top device kernels (torch profiler), to see which kernel "
                             "of an op takes its gpu_ms")
    parser.add_argument("--device", default="cuda", choices=["cuda", "cpu"],
                        help="cpu only checks that the script runs (the torch reference, tiny timings)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="results folder (default benchmarks/results)")
    return parser.parse_args(argv)


# ---------------------------------------------------------------------------------------------
# implementations: each returns a function of (q, k, v) [B, X, Y, H, D] -> out, or None + reason
# ---------------------------------------------------------------------------------------------


def natten_na2d(kernel_size: int):
    """``natten.na2d`` on its fastest path here, through surge_ops' ``natten`` backend, with NATTEN's
    ``torch_compile=True`` for the 16-bit inputs natten compiles (fp32 runs natten eagerly)."""
    harness.allow_natten_flex_compile()
    return lambda q, k, v: surge_ops.na2d(q, k, v, kernel_size, backend="natten",
                                          torch_compile=harness.natten_torch_compile(q.dtype))


def neighbourhood_mask_mod(kernel_size: int, side: int):
    """NATTEN's window rule (inward shift at the borders) over the row-major flattened side x side map."""

    def window_start(i):
        return torch.clamp(i - kernel_size // 2, 0, side - kernel_size)

    def neighbourhood(b, h, q_idx, kv_idx):
        qx, qy, kx, ky = q_idx // side, q_idx % side, kv_idx // side, kv_idx % side
        sx, sy = window_start(qx), window_start(qy)
        return (kx >= sx) & (kx < sx + kernel_size) & (ky >= sy) & (ky < sy + kernel_size)

    return neighbourhood


def neighbourhood_block_mask(kernel_size: int, side: int, device, block: int = 128):
    """The flex BlockMask of the neighbourhood, built from the windows' geometry instead of by
    evaluating the mask over all N x N pairs (``create_block_mask`` does that, and needs 256 GiB at
    512^2). Every listed block is a partial block (the mask_mod decides inside it); a query block's
    list holds every key block of the rows its windows touch, over the columns they touch: a
    superset of the blocks with a neighbour, so nothing is left out."""
    from torch.nn.attention.flex_attention import BlockMask

    n = side * side
    start = axis_window(side, kernel_size, 1, False)[0][:, 0].tolist()  # the reference's window rule
    lists = []
    for first in range(0, n, block):
        last = min(first + block, n) - 1
        (x0, y0), (x1, y1) = divmod(first, side), divmod(last, side)
        c0, c1 = (start[y0], start[y1] + kernel_size) if x0 == x1 else (0, side)
        blocks = set()
        for row in range(start[x0], start[x1] + kernel_size):
            blocks.update(range((row * side + c0) // block, (row * side + c1 - 1) // block + 1))
        lists.append(sorted(blocks))
    indices = torch.zeros(1, 1, len(lists), len(lists), dtype=torch.int32)  # flex wants one slot per key block
    for i, kv in enumerate(lists):
        indices[0, 0, i, :len(kv)] = torch.tensor(kv, dtype=torch.int32)
    counts = torch.tensor([len(kv) for kv in lists], dtype=torch.int32).view(1, 1, -1)
    return BlockMask.from_kv_blocks(counts.to(device), indices.to(device), BLOCK_SIZE=block,
                                    mask_mod=neighbourhood_mask_mod(kernel_size, side), seq_lengths=(n, n))


def flex_na2d(kernel_size: int, side: int, device):
    """torch flex attention over the flattened map with NATTEN's window rule as a block mask."""
    from torch.nn.attention.flex_attention import flex_attention

    mask = neighbourhood_block_mask(kernel_size, side, device)
    harness.allow_many_compiles()
    compiled = torch.compile(flex_attention, dynamic=False)

    def run(q, k, v):
        B, X, Y, H, D = q.shape
        to_bhnd = lambda t: t.reshape(B, X * Y, H, D).transpose(1, 2)  # noqa: E731
        out = compiled(to_bhnd(q), to_bhnd(k), to_bhnd(v), block_mask=mask)
        return out.transpose(1, 2).reshape(B, X, Y, H, D)

    return run


def autograd_only(q, k, v):
    """No attention: one elementwise op over the same three inputs. Its fwd+bwd row is what autograd's
    engine costs per ``torch.autograd.grad`` call on this host (the wall time every fwd+bwd row pays
    on top of its kernels; on a GPU the backward runs on the engine's device thread)."""
    return q + k + v


def surge_na2d(backend: str, kernel_size: int):
    return lambda q, k, v: surge_ops.na2d(q, k, v, kernel_size, backend=backend)


class KernelsOnly:
    """A kernel backend's forward/backward called directly: kernel time without the custom op, the
    dispatcher and autograd (their host cost dominates the small stages)."""

    def __init__(self, backend: str, kernel_size: int, side: int, main_loop: str | None = None):
        from surge_ops._checks import neighborhood
        from surge_ops.na2d.op import dispatcher

        self.backend = dispatcher.get(backend)
        self.nb = neighborhood(kernel_size, 1, False, (side, side))
        if main_loop is not None:
            from surge_ops.na2d import triton as na2d_triton

            self.backend = MainLoop(main_loop, na2d_triton)

    def forward(self, q, k, v):
        return self.backend.forward(q, k, v, self.nb, q.shape[-1] ** -0.5)

    def forward_and_backward(self, q, k, v):
        scale = q.shape[-1] ** -0.5
        out, lse = self.backend.forward(q, k, v, self.nb, scale)
        grad = torch.randn_like(out)
        return lambda: self.backend.backward(grad, q, k, v, *self.backend.forward(q, k, v, self.nb, scale), self.nb,
                                             scale)


class MainLoop:
    """The Triton backend with its main loop named, forward and backward."""

    def __init__(self, main_loop: str, module):
        self.main_loop, self.module = main_loop, module

    def forward(self, q, k, v, nb, scale):
        return self.module.forward(q, k, v, nb, scale, main_loop=self.main_loop)

    def backward(self, *args):
        return self.module.backward(*args, main_loop=self.main_loop)


def na2d_impl(name: str, kernel_size: int, side: int, device):
    """(function, None) or (None, reason it cannot run here)."""
    available = surge_ops.backends()["na2d"]
    if name.endswith("-kernels"):
        backend, _, main_loop = name.removesuffix("-kernels").removesuffix(PACKED).partition("-")
        reason = available.get(backend, f"no {backend} backend")
        if reason is None and main_loop:
            reason = main_loop_refusal(main_loop, kernel_size, side, device)
        return (KernelsOnly(backend, kernel_size, side, main_loop or None), None) if reason is None else (None, reason)
    if name in ("triton", "cuda"):
        reason = available.get(name, f"no {name} backend")
        return (surge_na2d(name, kernel_size), None) if reason is None else (None, reason)
    if name == "reference":
        return surge_na2d("torch", kernel_size), None
    if name == "autograd-only":
        return autograd_only, None
    if name == "natten":
        if available.get("natten") is not None:
            return None, available["natten"]
        return natten_na2d(kernel_size), None
    return flex_na2d(kernel_size, side, device), None


def main_loop_refusal(main_loop: str, kernel_size: int, side: int, device) -> str | None:
    if main_loop != "tma":
        return None
    from surge_ops._checks import neighborhood
    from surge_ops.na2d import triton as na2d_triton

    probe = torch.empty(1, side, side, 1, 64, device=device, dtype=torch.bfloat16)  # fp32 rows say why at call time
    return na2d_triton.tma_refusal(probe, probe, probe, probe, neighborhood(kernel_size, 1, False, (side, side)))


def tma_tile_sweep(name: str):
    """(label, context manager) per autotuning tile of the TMA main loop: inside it, the kernel runs that tile."""
    import contextlib

    from surge_ops.na2d import tma_kernels as tk

    @contextlib.contextmanager
    def only(tile):
        kernel = tk.na2d_fwd_tma
        saved = kernel.configs, dict(kernel.cache)
        kernel.configs, kernel.cache = [tk.config(tile)], {}
        try:
            yield
        finally:
            kernel.configs, kernel.cache = saved[0], saved[1]

    tag = lambda t: f"{t[0]}x{t[1]}x{t[2]},w{t[3]},s{t[4]}{',persistent' if t[5] else ''}"  # noqa: E731
    return [(f"{name}[{tag(tile)}]", only(tile)) for tile in tk.TILES]


class FusedKernelsOnly:
    """The fused core's backend forward + backward called directly (no custom op, dispatch, autograd)."""

    def __init__(self, backend, heads: int, kernel_size: int):
        self.backend, self.heads, self.kernel_size = backend, heads, kernel_size

    def _args(self, qkv):
        from surge_ops._checks import neighborhood

        nb = neighborhood(self.kernel_size, 1, False, qkv.shape[1:3])
        return (self.heads, nb, 1e-6, True, (qkv.shape[-1] // (3 * self.heads)) ** -0.5)

    def forward(self, qkv, *params):
        args = self._args(qkv)
        return lambda: self.backend.forward(qkv, list(params), *args)

    def forward_and_backward(self, qkv, *params):
        args = self._args(qkv)
        grad = self.grad = torch.randn_like(self.backend.forward(qkv, list(params), *args)[0])

        def step():  # returns (d qkv, d q_norm_weight, d q_norm_bias, d k_norm_weight, d k_norm_bias)
            out, lse = self.backend.forward(qkv, list(params), *args)
            return self.backend.backward(grad, qkv, list(params), out, lse, *args)

        return step


def fused_impl(name: str, heads: int, kernel_size: int):
    if name.endswith("-kernels"):
        from surge_ops.qknorm_rope.op import dispatcher

        variant = name.removeprefix("fused-").removesuffix("-kernels")
        backend, _, main_loop = variant.partition("-")
        reason = surge_ops.backends()["na2d_qknorm_rope"].get(backend, f"no {backend} backend")
        if reason is not None:
            return None, reason
        if main_loop:  # fused-triton-tma-kernels: a row pass, then the TMA main loop
            from surge_ops.qknorm_rope.triton import TritonBackend

            reason = main_loop_refusal(main_loop, kernel_size, 64, torch.device("cuda" if torch.cuda.is_available() else "cpu"))
            if reason is not None:
                return None, reason
            return FusedKernelsOnly(TritonBackend(main_loop=main_loop), heads, kernel_size), None
        return FusedKernelsOnly(dispatcher.get(backend), heads, kernel_size), None
    if name.startswith("fused-"):
        backend = name.removeprefix("fused-")
        reason = surge_ops.backends()["na2d_qknorm_rope"].get(backend, f"no {backend} backend")
        if reason is not None:
            return None, reason
        return (lambda qkv, *p: surge_ops.na2d_qknorm_rope(qkv, *p, heads=heads, kernel_size=kernel_size,
                                                           backend=backend)), None
    if surge_ops.backends()["na2d"].get("natten") is not None:
        return None, surge_ops.backends()["na2d"]["natten"]
    attend = natten_na2d(kernel_size)

    def unfused(qkv, qw, qb, kw, kb):
        B, X, Y, C = qkv.shape
        D = C // (3 * heads)
        q, k, v = qkv.view(B, X, Y, 3, heads, D).unbind(3)
        sin, cos = rope_tables(X, Y, D, rope_temperature(kernel_size), qkv.device)
        q = apply_rope(F.layer_norm(q, (D,), qw, qb, 1e-6), sin, cos)
        k = apply_rope(F.layer_norm(k, (D,), kw, kb, 1e-6), sin, cos)
        return attend(q, k, v).flatten(-2)

    return unfused, None


# ---------------------------------------------------------------------------------------------
# timing
# ---------------------------------------------------------------------------------------------


def forward_and_backward(fn, inputs):
    leaves = [t.detach().requires_grad_() for t in inputs]
    grad = torch.randn_like(fn(*leaves))

    def step():
        out = fn(*leaves)
        torch.autograd.grad(out, leaves, grad)

    return step


def attention_costs(side, heads, D, k, elem, fwd_only: bool, batch: int):
    n = batch * side * side * heads
    fwd_bytes = 4 * n * D * elem + 4 * n
    if fwd_only:
        return fwd_bytes, 4 * n * k * k * D
    return fwd_bytes + 8 * n * D * elem + 8 * n, 14 * n * k * k * D


def time_row(label: dict, make_step, bytes_moved, flops, dtype, args, device):
    """Times ``make_step()`` (built here, so a failure while building it is also just a row)."""
    try:
        step = make_step()
        ms = harness.time_ms(step, warmup=3, iters=args.iters, device=device)
        gpu_ms = harness.device_ms(step, device=device)
        extra = {}
        if args.profile_host:
            extra["host_profile"] = harness.profile_step(step, top=8, device=device, host=True)
        if args.profile_kernels:
            extra["kernel_profile"] = harness.profile_step(step, top=8, device=device)
    except Exception as exc:  # a failing implementation is a row, not the end of the run
        return {**label, "ms": None, "note": f"failed: {type(exc).__name__}: {str(exc).splitlines()[0][:120]}"}
    floor = harness.floor_ms(bytes_moved=bytes_moved, flops=flops, dtype=dtype, tf32=args.tf32, device=device)
    return {**label, "ms": ms, "gpu_ms": gpu_ms, "floor_ms": floor, "x_floor": ms / floor,
            "gpu_x_floor": gpu_ms / floor, **extra}


def na2d_rows(args, side, dtype_name, device):
    heads, D, k = NAD_STAGES[side], args.head_dim, args.kernel_size
    dtype = DTYPES[dtype_name]
    gen = torch.Generator(device).manual_seed(side)
    separate = [torch.randn(args.batch, side, side, heads, D, generator=gen, device=device, dtype=dtype)
                for _ in range(3)]
    packed = torch.stack(separate, dim=3).unbind(3) if any(PACKED in i for i in args.impls) else None
    for name in (i for i in args.impls if i in NA2D_IMPLS):
        q, kk, v = packed if PACKED in name else separate
        fn, reason = na2d_impl(name, k, side, device)
        for pass_name in args.passes:
            label = {"op": "na2d", "stage": f"{side}^2x{heads}", "dtype": dtype_name, "impl": name, "pass": pass_name}
            if fn is None:
                yield {**label, "ms": None, "note": f"unavailable: {reason}"}
                continue
            if isinstance(fn, KernelsOnly):
                make_step = (lambda fn=fn: (lambda: fn.forward(q, kk, v))) if pass_name == "fwd" else (
                    lambda fn=fn: fn.forward_and_backward(q, kk, v))
            elif pass_name == "fwd":
                make_step = lambda fn=fn: (lambda: fn(q, kk, v))  # noqa: E731
            else:
                make_step = lambda fn=fn: forward_and_backward(fn, (q, kk, v))  # noqa: E731
            bytes_moved, flops = attention_costs(side, heads, D, k, q.element_size(), pass_name == "fwd", args.batch)
            yield time_row(label, make_step, bytes_moved, flops, dtype, args, device)
            if args.tma_tiles and name.startswith("triton-tma") and pass_name == "fwd":
                for tile_name, only in tma_tile_sweep(name):
                    with only:
                        yield time_row({**label, "impl": tile_name}, make_step, bytes_moved, flops, dtype, args, device)


def fused_rows(args, side, dtype_name, device):
    heads, D, k = NAD_STAGES[side], args.head_dim, args.kernel_size
    dtype = DTYPES[dtype_name]
    gen = torch.Generator(device).manual_seed(side + 1)
    qkv = torch.randn(args.batch, side, side, 3 * heads * D, generator=gen, device=device, dtype=dtype)
    params = [torch.randn(D, generator=gen, device=device, dtype=dtype) * 0.2 + offset for offset in (1, 0, 1, 0)]
    for name in (i for i in args.impls if i in FUSED_IMPLS):
        fn, reason = fused_impl(name, heads, k)
        for pass_name in args.fused_passes:
            label = {"op": "qknorm_rope+na2d", "stage": f"{side}^2x{heads}", "dtype": dtype_name, "impl": name,
                     "pass": pass_name}
            if fn is None:
                yield {**label, "ms": None, "note": f"unavailable: {reason}"}
                continue
            fwd_only = pass_name == "fwd"
            bytes_moved, flops = attention_costs(side, heads, D, k, qkv.element_size(), fwd_only, args.batch)
            if isinstance(fn, FusedKernelsOnly):
                make_step = (lambda fn=fn: fn.forward(qkv, *params)) if fwd_only else (
                    lambda fn=fn: fn.forward_and_backward(qkv, *params))
            elif fwd_only:
                make_step = lambda fn=fn: (lambda: fn(qkv, *params))  # noqa: E731
            else:
                make_step = lambda fn=fn: forward_and_backward(fn, (qkv, *params))  # noqa: E731
            yield time_row(label, make_step, bytes_moved, flops, dtype, args, device)


def add_speedups(rows):
    """Speed-ups against NATTEN (na2d) and against the unfused chain (fused core), row by row."""
    base = {}
    for r in rows:
        if r.get("ms") and r["impl"] in ("natten", "unfused-natten"):
            base[(r["op"], r["stage"], r["dtype"], r["pass"])] = r["ms"]
    for r in rows:
        ref = base.get((r["op"], r["stage"], r["dtype"], r["pass"]))
        if r.get("ms") and ref:
            r["speedup_vs_natten"] = ref / r["ms"]


def kernel_profile_table(profiles: list[dict], top: int = 4) -> str:
    """The ``--profile-kernels`` results as one markdown table: each row's top kernels, time a call."""
    lines = [{"stage": p["stage"], "dtype": p["dtype"], "impl": p["impl"], "pass": p["pass"],
              "kernel": k["kernel"].split("(")[0].removeprefix("void "), "us_per_call": 1e3 * k["ms_per_call"],
              "share": k["share"]}
             for p in profiles for k in p["kernels"][:top]]
    return harness.markdown_table(lines)


def cell(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def main(argv=None):
    args = parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_na2d.py times GPU kernels: no CUDA device is visible (--device cpu to check the script)")
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    ceilings = {"copy_GBps": harness.copy_bandwidth_gbs(device),
                **{f"matmul_TFLOPs_{n}": harness.matmul_tflops(d, args.tf32, device) for n, d in DTYPES.items()}}
    print("ceilings:", {k: round(v, 1) for k, v in ceilings.items()}, flush=True)
    columns = ["op", "stage", "dtype", "impl", "pass", "ms", "gpu_ms", "floor_ms", "x_floor", "gpu_x_floor", "note"]
    policy = "tf32" if args.tf32 else "fp32-strict (fp32 rows); bf16 inputs"
    extra = {"ceilings": ceilings, "policy": policy, "kernel_size": args.kernel_size, "head_dim": args.head_dim,
             "interrupted": True, "host_profiles": [], "kernel_profiles": []}
    rows = []

    def write():  # after every row: a run killed mid-way (a hung compile) keeps what it measured
        add_speedups(rows)
        sections = {"Top kernels of each row": kernel_profile_table(extra["kernel_profiles"])} \
            if extra["kernel_profiles"] else None
        return harness.write_results("bench_na2d", rows, device=device, extra=extra, out_dir=args.out,
                                     sections=sections)

    try:
        for side in args.stages:
            for dtype_name in args.dtypes:
                producers = [na2d_rows(args, side, dtype_name, device)]
                if not args.no_fused:
                    producers.append(fused_rows(args, side, dtype_name, device))
                for producer in producers:
                    for row in producer:
                        for profile in ("host_profile", "kernel_profile"):
                            if profile in row:
                                extra[profile + "s"].append({**{c: row[c] for c in columns[:5]}, **row.pop(profile)})
                        rows.append(row)
                        print("  ".join(cell(row.get(c, "")) for c in columns), flush=True)
                        write()
                if device.type == "cuda":
                    torch.cuda.empty_cache()
        extra["interrupted"] = False
    except KeyboardInterrupt:  # e.g. `timeout -s INT`: keep the rows measured so far
        print("interrupted: writing the rows measured so far", flush=True)
    path = write()
    print()
    print(harness.markdown_table(rows))
    print(f"\nwritten: {path}")


if __name__ == "__main__":
    main()
