"""Host time of one ``surge_ops`` call on top of its kernel: checks, backend selection, custom op.

A NAD forward makes one attention call per block (15 at 512 x 512), so a few tens of microseconds of
Python per call add up to a visible share of the decoder's latency in eager mode. This script times,
on a small map (so the kernel itself is short), per call and without synchronising:

* ``backend``: the chosen backend's ``forward`` alone (the kernel launch and its allocations);
* ``public (inference)``: ``surge_ops.na2d`` / ``na2d_qknorm_rope`` without gradients, which runs the
  backend directly (``surge_ops._dispatch.plain_eager``);
* ``custom op``: the ``torch.library`` custom op that torch.compile and autograd go through;
* ``public (grad)``: the public call on inputs that require grad (recording autograd), and
  ``public fwd+bwd`` / ``custom op fwd+bwd``: a forward and ``torch.autograd.grad`` through either path.

The overhead of a path is its time minus ``backend``. ``--stub`` registers a backend that only
allocates its outputs, so that on a CPU (where the reference's compute would drown it) the rows show
the Python layers alone. ``--profile N`` adds, per backend, the N functions with the most own time
under cProfile in its ``backend`` and ``public (inference)`` paths: where a launch's host time goes
(Triton's launcher and autotuner, tensor descriptors, our checks).

Examples:
  python benchmarks/bench_dispatch.py                 # CUDA backend when built, else the best here
  python benchmarks/bench_dispatch.py --device cpu --stub
  python benchmarks/bench_dispatch.py --backends cuda triton triton-tma --dtype bf16 --head-dim 64 --profile 15
  python benchmarks/bench_dispatch.py --decoder --triton-launch cached triton   # a whole eager decoder forward
  python benchmarks/bench_dispatch.py --decoder --weight-casts cached autocast
"""

from __future__ import annotations

import argparse
import cProfile
import io
import itertools
import pathlib
import pstats
import statistics
import sys
import time

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from benchmarks import harness  # noqa: E402
import surge_ops  # noqa: E402
from surge_ops import _checks, _launch  # noqa: E402
from surge_ops._backend import Backend  # noqa: E402
from surge_ops.na2d import op as na2d_op  # noqa: E402
from surge_ops.qknorm_rope import op as fused_op  # noqa: E402


def host_us(fn, iters: int, device: str, blocks: int = 20) -> float:
    """Median over ``blocks`` blocks of the mean host time of a call (a shared host's hiccups drop out)."""
    for _ in range(max(10, iters // 10)):
        fn()
    harness.synchronize(torch.device(device))
    per_block = max(1, iters // blocks)
    samples = []
    for _ in range(blocks):
        start = time.perf_counter()
        for _ in range(per_block):
            fn()
        samples.append((time.perf_counter() - start) / per_block * 1e6)
    harness.synchronize(torch.device(device))
    return statistics.median(samples)


class StubBackend(Backend):
    """Allocates the outputs a backend would return and computes nothing."""

    name = "stub"

    def forward(self, x, *args):
        if x.dim() == 5:  # na2d: q, k, v, nb, scale
            return torch.empty_like(x), x.new_empty(x.shape[:-1])
        heads = args[1]  # fused: qkv, norm_params, heads, ...
        return x.new_empty(*x.shape[:-1], x.shape[-1] // 3), x.new_empty(*x.shape[:-1], heads)

    def backward(self, grad_out, *args):
        if grad_out.dim() == 5:  # na2d: grad_out, q, k, v, out, lse, nb, scale
            return tuple(torch.empty_like(t) for t in args[:3])
        qkv, params = args[0], args[1]
        return (torch.empty_like(qkv), *(torch.empty_like(p) for p in params))


def backward_through(forward, leaves):
    def step():
        out = forward()
        out = out[0] if isinstance(out, tuple) else out
        torch.autograd.grad(out, leaves, torch.ones_like(out))

    return step


def profile_top(fn, calls: int, top: int, sort: str = "tottime") -> str:
    """The ``top`` functions by own time (``sort="cumulative"``: by time inside them) over ``calls``
    calls of ``fn`` (cProfile), as a code block."""
    fn()
    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(calls):
        fn()
    profiler.disable()
    text = io.StringIO()
    pstats.Stats(profiler, stream=text).strip_dirs().sort_stats(sort).print_stats(top)
    body = text.getvalue()
    return "```\n" + body[body.find("ncalls") if "ncalls" in body else 0:].rstrip() + "\n```"


DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def na2d_paths(backend: str | None, device: str, side: int, heads: int, head_dim: int, kernel_size: int,
               dtype=torch.float32):
    q = torch.randn(1, side, side, heads, head_dim, device=device, dtype=dtype)
    nb = _checks.neighborhood(kernel_size, 1, False, (side, side))
    scale = head_dim**-0.5
    chosen = na2d_op.dispatcher.select(backend, q, q, q, nb, scale)
    if chosen.delegate is not None:  # natten runs its own op (no custom op of ours to skip)
        chosen = na2d_op.dispatcher.select("torch", q, q, q, nb, scale)
    leaf = q.clone().requires_grad_()
    flat = (list(nb.kernel_size), list(nb.dilation), list(nb.is_causal), scale, chosen.name)
    return chosen.name, {
        "backend": lambda: chosen.forward(q, q, q, nb, scale),
        "public (inference)": lambda: surge_ops.na2d(q, q, q, kernel_size, backend=chosen.name),
        "custom op": lambda: na2d_op.na2d_forward(q, q, q, *flat),
        "public (grad)": lambda: surge_ops.na2d(leaf, leaf, leaf, kernel_size, backend=chosen.name),
        "public fwd+bwd": backward_through(lambda: surge_ops.na2d(leaf, leaf, leaf, kernel_size, backend=chosen.name),
                                           [leaf]),
        "custom op fwd+bwd": backward_through(lambda: na2d_op.na2d_forward(leaf, leaf, leaf, *flat), [leaf]),
    }


def fused_paths(backend: str | None, device: str, side: int, heads: int, head_dim: int, kernel_size: int,
                dtype=torch.float32):
    qkv = torch.randn(1, side, side, 3 * heads * head_dim, device=device, dtype=dtype)
    params = [torch.ones(head_dim, device=device), torch.zeros(head_dim, device=device)] * 2
    nb = _checks.neighborhood(kernel_size, 1, False, (side, side))
    scale = head_dim**-0.5
    chosen = fused_op.dispatcher.select(backend, qkv, params, heads, nb, 1e-6, True, scale)
    leaf = qkv.clone().requires_grad_()
    kw = dict(heads=heads, kernel_size=kernel_size, backend=chosen.name)
    custom = (heads, list(nb.kernel_size), list(nb.dilation), 1e-6, True, scale, chosen.name)
    return chosen.name, {
        "backend": lambda: chosen.forward(qkv, params, heads, nb, 1e-6, True, scale),
        "public (inference)": lambda: surge_ops.na2d_qknorm_rope(qkv, *params, **kw),
        "custom op": lambda: fused_op.na2d_qknorm_rope_forward(qkv, *params, *custom),
        "public (grad)": lambda: surge_ops.na2d_qknorm_rope(leaf, *params, **kw),
        "public fwd+bwd": backward_through(lambda: surge_ops.na2d_qknorm_rope(leaf, *params, **kw), [leaf]),
        "custom op fwd+bwd": backward_through(lambda: fused_op.na2d_qknorm_rope_forward(leaf, *params, *custom),
                                              [leaf]),
    }


def decoder_forwards(device: str, size: int, scale_name: str = "paper", train: bool = False) -> dict:
    """Eager bf16 forwards of NAD (its default execution) and ConvStack-L, decoder alone, batch 1: what
    ``--decoder`` times; ``train``: their training steps instead (bench_decoder.py's: forward under
    autocast, backward, AdamW). ConvStack-L launches no Triton kernel, so it shows how far the host drifts."""
    from benchmarks import bench_decoder as bd

    scale, policy = bd.SCALES[scale_name], bd.POLICIES["bf16"]
    if train:  # NAD's default execution, as the forwards have it
        return {bd.DECODER_LABEL[name]: bd.make_workload(bd.Case("train", "none", name, bd.NO_BACKEND, "bf16", size, 1),
                                                         scale, torch.device(device)).once for name in bd.DECODERS}
    features = bd.decoder_inputs(1, size // bd.UPSAMPLING, scale, device)
    forwards = {}
    for name in bd.DECODERS:
        decoder = bd.build_decoder(name, scale).to(device).eval()

        def forward(decoder=decoder):
            with torch.no_grad(), policy.autocast_scope(torch.device(device)):
                bd.run_decoder(decoder, features)

        forwards[bd.DECODER_LABEL[name]] = forward
    return forwards


def forward_census(forward, device: torch.device) -> dict:
    """What one forward asks of the host: the torch ops it dispatches (a dispatch mode sees the
    surge_ops calls as their custom ops), the casts among them (``_to_copy``: autocast recasting
    weights each forward), and on a GPU the kernels it launches (the profiler's count). Of a training
    step the ops are the calling thread's: on a GPU autograd runs the backward on its device thread,
    which the dispatch mode does not see (the kernel count has the backward's too)."""
    import collections

    from torch.utils._python_dispatch import TorchDispatchMode

    counts = collections.Counter()

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            counts["surge_ops calls" if func.namespace == "surge_ops" else "torch ops"] += 1
            counts["casts"] += func.__name__.startswith("_to_copy")
            return func(*args, **(kwargs or {}))

    with Count():
        forward()
    census = {"torch_ops": counts["torch ops"], "surge_ops_calls": counts["surge_ops calls"], "casts": counts["casts"]}
    if device.type == "cuda":
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            forward()
            harness.synchronize(device)
        census["kernels"] = len(harness.device_kernels(prof.events()))
    return census


WEIGHT_CASTS = {"cached": True, "autocast": False}  # surge.models.weight_casts on, or autocast casting every call


def interleaved_decoder_rows(args) -> tuple[list[dict], dict[str, str]]:
    """Host and wall time of one eager decoder forward per launch path and weight-cast mode, the
    combinations alternating block by block (a host that drifts moves every one alike), the median
    over blocks; with ``--profile N``, each decoder's N functions with the most own time and the N
    with the most time inside them (cProfile, ten forwards with the first launch path and cast mode)."""
    from surge.models import weight_casts

    train = args.decoder_pass == "train"
    forwards = decoder_forwards(args.device, args.decoder_size, args.decoder_scale, train)
    device = torch.device(args.device)
    what = "training step" if train else "eager forward"
    modes = list(itertools.product(args.triton_launch, args.weight_casts))
    samples = {(label, *mode): ([], []) for label in forwards for mode in modes}
    for launch, casts in modes:  # compiles, autotunes and fills each path's caches
        with _launch.launch_path(launch), weight_casts.enabled(WEIGHT_CASTS[casts]):
            for forward in forwards.values():
                forward()
    harness.synchronize(device)
    for _ in range(args.decoder_blocks):
        for (label, launch, casts), (host, wall) in samples.items():
            forward = forwards[label]
            with _launch.launch_path(launch), weight_casts.enabled(WEIGHT_CASTS[casts]):
                harness.synchronize(device)
                start = time.perf_counter()
                for _ in range(args.decoder_calls):
                    forward()
                issued = time.perf_counter()
                harness.synchronize(device)
                done = time.perf_counter()
            host.append((issued - start) / args.decoder_calls * 1e3)
            wall.append((done - start) / args.decoder_calls * 1e3)
    census = {}
    for label, forward in forwards.items():
        for casts in args.weight_casts:
            with weight_casts.enabled(WEIGHT_CASTS[casts]):
                census[label, casts] = forward_census(forward, device)
    rows = []
    for (label, launch, casts), (host, wall) in samples.items():
        rows.append({"op": f"{label} decoder {args.decoder_size}px bf16", "backend": "default", "triton_launch": launch,
                     "weight_casts": casts, "path": what, "host_ms": statistics.median(host),
                     "wall_ms": statistics.median(wall), "wall_ms_spread": max(wall) - min(wall),
                     **census[label, casts]})
        print(f"{label:12s} {launch:6s} {casts:8s} {what} host {rows[-1]['host_ms']:7.2f} ms  "
              f"wall {rows[-1]['wall_ms']:7.2f} ms  ({census[label, casts]})")
    sections = {}
    if args.profile:
        launch, casts = modes[0]
        with _launch.launch_path(launch), weight_casts.enabled(WEIGHT_CASTS[casts]):
            for label, forward in forwards.items():
                for sort, by in (("tottime", "own time"), ("cumulative", "time inside")):
                    title = f"{label} {what} ({launch} launch, {casts} casts): top {args.profile} by {by}"
                    sections[f"{title} over 10 calls"] = profile_top(forward, 10, args.profile, sort)
    return rows, sections


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--backend", "--backends", dest="backends", nargs="+", default=[None],
                        help="backends to time, one after the other ('auto', the default: what backend=None picks)")
    parser.add_argument("--dtype", choices=list(DTYPES), default="fp32")
    parser.add_argument("--head-dim", type=int, default=32)
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="also list the N functions with the most own time (cProfile) of each backend's "
                             "'backend' and 'public (inference)' paths (--decoder: of each decoder's forward, by own "
                             "time and by time inside)")
    parser.add_argument("--triton-launch", nargs="+", choices=_launch.PATHS, default=[_launch.current_path()],
                        help="how the Triton backends launch, each timed in turn: cached (a repeated call's compiled "
                             "kernel straight to Triton's launcher, the default) or triton (Triton's own per-call path)")
    parser.add_argument("--stub", action="store_true",
                        help="time the Python layers over a backend that computes nothing")
    parser.add_argument("--decoder", action="store_true",
                        help="instead: host and wall time of an eager bf16 decoder forward (NAD and ConvStack-L) "
                             "per --triton-launch path, the paths alternating block by block, and what one forward "
                             "dispatches (torch ops, surge_ops calls, casts, on a GPU kernels)")
    parser.add_argument("--weight-casts", nargs="+", choices=list(WEIGHT_CASTS), default=["cached"],
                        help="--decoder: the decoders' weight casts under autocast, each timed in turn: cached (the "
                             "default: cast once per weight version, surge.models.weight_casts) or autocast (recast "
                             "every call)")
    parser.add_argument("--decoder-pass", choices=("forward", "train"), default="forward",
                        help="--decoder: what is timed, counted and profiled: an inference forward, or a bf16 "
                             "training step (forward under autocast, backward, AdamW; NAD with its fused blocks) "
                             "whose backward's host time the forward's rows do not show")
    parser.add_argument("--decoder-size", type=int, default=512, help="--decoder: image side (a multiple of 16)")
    parser.add_argument("--decoder-scale", choices=("paper", "tiny"), default="paper",
                        help="--decoder: the decoders' widths (bench_decoder.py's scales; tiny for a CPU)")
    parser.add_argument("--decoder-blocks", type=int, default=10, help="--decoder: alternations")
    parser.add_argument("--decoder-calls", type=int, default=5, help="--decoder: forwards a block")
    parser.add_argument("--side", type=int, default=16, help="token map side (small: the kernel is not the point)")
    parser.add_argument("--iters", type=int, default=2000)
    parser.add_argument("--out", default="benchmarks/results", help="results folder")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.stub:
        for dispatcher in (na2d_op.dispatcher, fused_op.dispatcher):
            if "stub" not in dispatcher.names:
                dispatcher.register(StubBackend())
        args.backends = ["stub"]
    if args.decoder:
        extra = {"decoder_pass": args.decoder_pass, "decoder_size": args.decoder_size, "decoder_scale": args.decoder_scale, "blocks": args.decoder_blocks, "calls": args.decoder_calls,
                 "triton_launch": args.triton_launch, "weight_casts": args.weight_casts}
        rows, sections = interleaved_decoder_rows(args)
        path = harness.write_results("dispatch_decoder", rows, device=args.device, extra=extra, out_dir=args.out,
                                     sections=sections)
        print("written:", path)
        return
    rows, sections = [], {}
    for launch, requested in itertools.product(args.triton_launch, args.backends):
        requested = None if requested == "auto" else requested
        for op, paths in (("na2d", na2d_paths), ("na2d_qknorm_rope", fused_paths)):
            backend, fns = paths(requested, args.device, args.side, 2, args.head_dim, 5, DTYPES[args.dtype])
            base = None
            with _launch.launch_path(launch):
                for path, fn in fns.items():
                    us = host_us(fn, args.iters, args.device)
                    base = us if base is None else base
                    rows.append({"op": op, "backend": backend, "triton_launch": launch, "path": path, "host_us": us,
                                 "overhead_us": us - base})
                    print(f"{op:18s} {backend:10s} {launch:6s} {path:20s} {us:8.1f} us  (+{us - base:.1f})")
                    if args.profile and path in ("backend", "public (inference)"):
                        asked = "" if requested == backend else f" (asked: {requested or 'auto'})"
                        title = f"{op}, {backend}{asked}, {launch} launch, {path}: top {args.profile} by own time"
                        sections[f"{title} over 200 calls"] = profile_top(fn, 200, args.profile)
            harness.synchronize(torch.device(args.device))
    extra = {"side": args.side, "iters": args.iters, "stub": args.stub, "dtype": args.dtype, "head_dim": args.head_dim,
             "triton_launch": args.triton_launch}
    path = harness.write_results("dispatch", rows, device=args.device, extra=extra,
                                 out_dir=args.out, sections=sections)
    print("written:", path)


if __name__ == "__main__":
    main()
