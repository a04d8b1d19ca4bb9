"""Shared benchmark plumbing: timing, the two ceilings (copy bandwidth, matmul rate), result files.

Every benchmark reports time beside its floor: bytes moved once over the measured copy bandwidth, or
FLOPs over the measured matmul rate for the dtype, whichever is larger. Results go to
``benchmarks/results/<name>_<card>_<date>.json`` with the card, driver, versions, commit and command.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import os
import pathlib
import re
import statistics
import subprocess
import sys
import time
from typing import Callable, Iterable, Sequence

import torch

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def synchronize(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def time_ms(fn: Callable[[], object], *, warmup: int = 10, iters: int = 50, device="cuda") -> float:
    """Median wall time of ``fn`` in milliseconds, device-synchronised (CUDA events on a GPU)."""
    device = torch.device(device)
    for _ in range(warmup):
        fn()
    synchronize(device)
    samples = []
    if device.type == "cuda":
        for _ in range(iters):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            samples.append(start.elapsed_time(end))
    else:
        for _ in range(iters):
            t0 = time.perf_counter()
            fn()
            samples.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(samples)


def event_device_ms(event) -> float:
    """Device time of a profiler range (its kernels, children included), in ms summed over its calls."""
    return (getattr(event, "device_time_total", None) or getattr(event, "cuda_time_total", 0)) / 1e3


def range_kernel_ms(prof, labels) -> dict[str, float]:
    """Kernel time inside each ``record_function`` range named in ``labels``, in ms summed over its
    calls; a range nested in another (a stage's blocks inside the stage) is its own: the outer one's
    time leaves it out.

    Where the profile has the ranges' GPU-side spans (device events named like the range), each kernel
    on the GPU's timeline counts for the innermost span it starts in: on one stream a range's kernels
    run between its first and its last, so this also counts kernels the profiler ties to no op (those
    Triton launches). Elsewhere (:func:`correlated_kernel_ms`): the kernels of the range's ops.
    Not the span itself: in an eager, host-bound forward it holds idle gaps as long as the host time."""
    spans = [(e.time_range.start, e.time_range.end, e.name) for e in prof.events()
             if e.name in labels and _on_device(e) and getattr(e, "time_range", None) is not None]
    if not spans:
        return correlated_kernel_ms(prof, labels)
    totals = dict.fromkeys(labels, 0.0)
    for event in prof.events():
        if not _on_device(event) or event.name in totals or getattr(event, "time_range", None) is None:
            continue
        start, end = event.time_range.start, event.time_range.end
        holding = [(s_end - s_start, name) for s_start, s_end, name in spans if s_start <= start < s_end]
        if holding:
            totals[min(holding)[1]] += (end - start) / 1e3
    return totals


def _on_device(event) -> bool:
    return str(getattr(event, "device_type", "")).endswith("CUDA")


def correlated_kernel_ms(prof, labels) -> dict[str, float]:
    """Kernel time of each range's ops (and their children), each counted once, nested ranges left to
    themselves; kernels named like the range are its GPU-side span and are skipped."""
    totals = dict.fromkeys(labels, 0.0)

    def busy_us(event, label) -> float:
        own = sum(k.duration for k in getattr(event, "kernels", ()) if k.name != label)
        return own + sum(busy_us(child, label) for child in event.cpu_children if child.name not in totals)

    for event in prof.events():
        if event.name in totals and str(getattr(event, "device_type", "")).endswith("CPU"):
            totals[event.name] += busy_us(event, event.name) / 1e3
    return totals


def _self_device_us(event) -> float:
    """An event's own device time (the attribute's name changed across torch versions)."""
    return getattr(event, "self_device_time_total", None) or getattr(event, "self_cuda_time_total", 0)


def device_kernels(events) -> list:
    """The device-side events of a profile that are kernels or copies: not the GPU-side spans of
    ``record_function`` ranges (``Optimizer.step#AdamW.step``), whose time is their kernels' again."""
    return [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA
            and not getattr(e, "is_user_annotation", False)]


def top_events(prof, on_gpu: bool, top: int, calls: int) -> list[dict]:
    """The ``top`` events of a torch profile by self time (CUDA kernels on a GPU, CPU ops on a CPU),
    each with its time per profiled call and its share of the total."""

    def self_us(event):
        return _self_device_us(event) if on_gpu else event.self_cpu_time_total

    events = [e for e in prof.key_averages() if self_us(e) > 0]
    if on_gpu:
        events = device_kernels(events) or events
    total = sum(self_us(e) for e in events) or 1.0
    events.sort(key=self_us, reverse=True)
    return [{"kernel": e.key[:160], "calls": e.count, "ms_per_call": self_us(e) / 1e3 / calls,
             "share": self_us(e) / total} for e in events[:top]]


def profile_step(step: Callable[[], object], *, calls: int = 5, top: int = 10, device="cuda", host: bool = False) -> dict:
    """Host time per call and the top device kernels of ``calls`` calls of ``step`` (torch profiler);
    ``host=True`` lists the top host-side (CPU) operations instead, to find where host time goes."""
    from torch.profiler import ProfilerActivity, profile

    device = torch.device(device)
    on_gpu = device.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if on_gpu else [])
    for _ in range(3):
        step()
    synchronize(device)
    with profile(activities=activities) as prof:
        start = time.perf_counter()
        for _ in range(calls):
            step()
        host_ms = (time.perf_counter() - start) * 1e3 / calls
        synchronize(device)
    key = "host_ops" if host else "kernels"
    result = {"host_ms_per_call": host_ms, key: top_events(prof, on_gpu and not host, top, calls)}
    if on_gpu and not host:  # the summed kernel time: above the host time, the GPU sets the wall time
        kernels = device_kernels(prof.key_averages())
        result["device_ms_per_call"] = sum(_self_device_us(e) for e in kernels) / 1e3 / calls
    return result


def device_ms(fn: Callable[[], object], *, calls: int = 5, device="cuda") -> float:
    """Device time per call of ``fn``: the summed self time of its CUDA kernels (torch profiler).
    Unlike ``time_ms`` it leaves out host time and launch gaps, so it is what a kernel's floor is
    compared with when the host, not the GPU, sets the wall time."""
    from torch.profiler import ProfilerActivity, profile

    device = torch.device(device)
    if device.type != "cuda":
        return float("nan")
    fn()
    synchronize(device)
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(calls):
            fn()
        synchronize(device)
    kernels = device_kernels(prof.key_averages())
    total_us = sum(_self_device_us(e) for e in kernels)
    return total_us / 1e3 / calls


def allow_many_compiles(limit: int = 256) -> None:
    """Lets one process compile a function for every shape and dtype it times. Dynamo recompiles
    ``flex_attention`` for each (stage, dtype) and stops after ``recompile_limit`` (8 by default):
    past it, flex runs unfused and materialises the N x N scores (256 GiB at 512^2), which reads as
    an out-of-memory row that has nothing to do with the implementation being timed."""
    import torch._dynamo

    for name in ("recompile_limit", "cache_size_limit"):  # the second is the older name
        if hasattr(torch._dynamo.config, name):
            setattr(torch._dynamo.config, name, max(getattr(torch._dynamo.config, name), limit))


def allow_natten_flex_compile() -> None:
    """Opts in to natten's compiled flex attention, its fastest backend where it has no compiled
    library (natten warns that it cannot vouch for it). The calls that want it pass NATTEN's
    ``torch_compile`` through the op (:func:`natten_torch_compile`); nothing of surge_ops is switched."""
    import natten

    allow_many_compiles()

    for name in ("allow_flex_compile", "allow_flex_compile_backprop"):
        getattr(natten, name, lambda: None)()


def natten_flex_compiles() -> bool:
    """Whether natten's compiled flex attention is allowed in this process (natten's own opt-in,
    :func:`allow_natten_flex_compile`)."""
    try:
        import natten
    except ImportError:
        return False
    return bool(getattr(natten, "is_flex_compile_allowed", lambda: False)())


def natten_torch_compile(dtype: torch.dtype) -> bool:
    """NATTEN's ``torch_compile`` for a call in ``dtype``: on where natten may compile its flex attention
    and compiles that dtype (16 bits; fp32 runs natten eagerly)."""
    return dtype in (torch.float16, torch.bfloat16) and natten_flex_compiles()


def peak_memory_mib(fn: Callable[[], object], device="cuda") -> float:
    """Peak device memory allocated while running ``fn`` once, above what was allocated before (NaN off a
    GPU, where ``fn`` still runs: callers may rely on its effects)."""
    device = torch.device(device)
    if device.type != "cuda":
        fn()
        return float("nan")
    synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    base = torch.cuda.memory_allocated(device)
    fn()
    synchronize(device)
    return (torch.cuda.max_memory_allocated(device) - base) / 2**20


@functools.lru_cache(maxsize=None)
def copy_bandwidth_gbs(device: str = "cuda") -> float:
    """Device-to-device copy rate, counting bytes read plus bytes written (GB/s)."""
    n = 1 << 28 if torch.device(device).type == "cuda" else 1 << 24  # 1 GiB of fp32 on a GPU: far beyond L2
    src = torch.randn(n, device=device)
    dst = torch.empty_like(src)
    ms = time_ms(lambda: dst.copy_(src), warmup=3, iters=20, device=device)
    del src, dst
    return 2 * n * 4 / (ms * 1e-3) / 1e9


@functools.lru_cache(maxsize=None)
def matmul_tflops(dtype: torch.dtype = torch.bfloat16, tf32: bool = False, device: str = "cuda") -> float:
    """Dense matmul rate for ``dtype`` (fp32 in plain IEEE unless ``tf32``), on random data (TFLOP/s)."""
    n = 8192 if dtype != torch.float32 or tf32 else 4096
    if torch.device(device).type != "cuda":
        n = 1024  # a CPU needs seconds per 4096^3 product; 1024 is already past its caches
    a, b = torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype)
    previous = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = tf32
    try:
        ms = time_ms(lambda: a @ b, warmup=3, iters=10, device=device)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = previous
    return 2 * n**3 / (ms * 1e-3) / 1e12


def floor_ms(*, bytes_moved: float = 0.0, flops: float = 0.0, dtype=torch.bfloat16, tf32=False, device="cuda") -> float:
    """The larger of bytes / copy bandwidth and FLOPs / matmul rate, in milliseconds."""
    memory = bytes_moved / (copy_bandwidth_gbs(device) * 1e9) * 1e3
    compute = flops / (matmul_tflops(dtype, tf32, device) * 1e12) * 1e3 if flops else 0.0
    return max(memory, compute)


def card_name(device="cuda") -> str:
    if torch.device(device).type == "cuda" and torch.cuda.is_available():
        return torch.cuda.get_device_name(device)
    return "cpu"


@functools.lru_cache(maxsize=None)  # per process: results are rewritten after every row
def _driver() -> str | None:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20)
        return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else None
    except (OSError, subprocess.SubprocessError, IndexError):
        return None


@functools.lru_cache(maxsize=None)
def _commit() -> str | None:
    """HEAD's short hash, with "+dirty" when tracked files differ from it (the numbers then belong to
    the working tree, not to that commit). ``SURGE_SOURCE_COMMIT`` names it instead, for a copy of the
    tree whose ``.git`` is not the tree's own (a machine the working tree was copied to)."""
    if os.environ.get("SURGE_SOURCE_COMMIT"):
        return os.environ["SURGE_SOURCE_COMMIT"]
    here = pathlib.Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=here).stdout.strip()
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                 text=True, timeout=10, cwd=here).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("+dirty" if changed else "")) or None


def environment(device="cuda") -> dict:
    try:
        import triton

        triton_version = triton.__version__
    except ImportError:
        triton_version = None
    return {
        "card": card_name(device),
        "driver": _driver(),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "triton": triton_version,
        "commit": _commit(),
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d"),
        "command": " ".join([pathlib.Path(sys.executable).name, *sys.argv]),
    }


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower()


def write_results(name: str, rows: Sequence[dict], *, device="cuda", extra: dict | None = None,
                  out_dir: pathlib.Path | str | None = None, sections: dict[str, str] | None = None) -> pathlib.Path:
    """Writes ``{"env": ..., "rows": [...]}`` as JSON and the same rows as a markdown table beside it,
    followed by ``sections`` (title -> markdown)."""
    env = environment(device)
    out_dir = pathlib.Path(out_dir) if out_dir else RESULTS
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{name}_{slug(env['card'])}_{env['date']}"
    path = out_dir / f"{stem}.json"
    path.write_text(json.dumps({"env": env, **(extra or {}), "rows": list(rows)}, indent=1, default=str))
    (out_dir / f"{stem}.md").write_text(
        f"# {name} on {env['card']} ({env['date']})\n\n`{env['command']}` at commit {env['commit']}, "
        f"torch {env['torch']}, triton {env['triton']}, driver {env['driver']}\n\n{markdown_table(rows)}\n"
        + "".join(f"\n## {title}\n\n{body}\n" for title, body in (sections or {}).items())
    )
    return path


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def markdown_table(rows: Iterable[dict]) -> str:
    rows = list(rows)
    if not rows:
        return "(no rows)"
    columns = list(dict.fromkeys(key for row in rows for key in row))
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(row.get(c, "")) for c in columns) + " |" for row in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# per-op scripts timed over the NAD's stage shapes (bench_block_tail.py, bench_nad_block.py)
# ---------------------------------------------------------------------------------------------

OP_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def stage_type(stages: dict[str, tuple[int, int]]) -> Callable[[str], tuple[int, int]]:
    """An argparse type for a stage: one of ``stages``' names, or SIDExWIDTH."""
    import argparse

    def parse(text: str) -> tuple[int, int]:
        if text in stages:
            return stages[text]
        try:
            side, width = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"a stage is SIDExWIDTH (e.g. 512x64) or one of {list(stages)}, "
                                             f"got {text!r}") from None
        return side, width

    return parse


def add_stage_arguments(parser, stages: dict[str, tuple[int, int]], variants: Sequence[str],
                        default_variants: Sequence[str]) -> None:
    """The arguments every per-op stage script takes."""
    parser.add_argument("--stages", nargs="+", type=stage_type(stages), default=list(stages.values()),
                        help=f"SIDExWIDTH maps (default: the NAD stages {list(stages)})")
    parser.add_argument("--dtypes", nargs="+", choices=sorted(OP_DTYPES), default=["bf16"])
    parser.add_argument("--variants", nargs="+", choices=variants, default=list(default_variants))
    parser.add_argument("--passes", nargs="+", choices=["fwd", "fwd+bwd"], default=["fwd", "fwd+bwd"],
                        help="forward only, and forward + backward to every input and weight")
    parser.add_argument("--batch", type=int, default=1)
    add_timing_arguments(parser, warmup=10, iters=50)


def add_timing_arguments(parser, warmup: int, iters: int) -> None:
    """The arguments every per-op timing script takes after its own: TF32, warmup and timed calls, the
    device (None without a GPU: the script asks for --device cpu) and the results folder."""
    parser.add_argument("--tf32", action="store_true", help="fp32 matmuls on TF32 (torch.backends.cuda.matmul)")
    parser.add_argument("--warmup", type=int, default=warmup)
    parser.add_argument("--iters", type=int, default=iters, help="timed calls; the median is reported")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else None,
                        help="cuda (default when present) or cpu (a smoke run: timings of the interpreter)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="results folder (default: benchmarks/results)")


def run_stages(name: str, title: str, args, bench_stage: Callable[..., list[dict]]) -> pathlib.Path:
    """Every (pass, dtype, stage) row of a per-op script, written as ``name``'s result; an interrupt
    (``timeout -s INT``) keeps the rows measured so far."""
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    print(f"{title} on {card_name(device)}, copy bandwidth {copy_bandwidth_gbs(device.type):.0f} GB/s", flush=True)
    rows, interrupted = [], False
    try:
        for pass_name in args.passes:
            for dtype_name in args.dtypes:
                for side, width in args.stages:
                    rows.extend(bench_stage(side, width, dtype_name, pass_name, args, device))
    except KeyboardInterrupt:
        interrupted = True
        print("interrupted: writing the rows measured so far", flush=True)
    extra = {"copy_bandwidth_gbs": copy_bandwidth_gbs(device.type), "interrupted": interrupted}
    path = write_results(name, rows, device=device, extra=extra, out_dir=args.out)
    print(markdown_table(rows))
    print(f"wrote {path}")
    return path


def time_variants(base: dict, args, device, prepare: Callable[[str], tuple], unavailable: Callable, reference,
                  floor: float) -> list[dict]:
    """One row per ``args.variants`` entry: ``base`` plus its wall and device time beside ``floor``, its
    speed-up over the ``chain`` variant and its error against ``reference``. ``prepare(variant)`` returns
    (its output, the step to time); a variant that fails is a row saying why, not the end of the run."""
    rows, chain_ms = [], None
    for variant in args.variants:
        row = {**base, "variant": variant}
        reason = unavailable(variant, device)
        if reason is not None:
            rows.append({**row, "skipped": reason})
            continue
        try:
            out, step = prepare(variant)
            ms = time_ms(step, warmup=args.warmup, iters=args.iters, device=device)
            gpu_ms = device_ms(step, device=device)
        except Exception as exc:  # noqa: BLE001
            rows.append({**row, "failed": f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"})
            continue
        chain_ms = ms if variant == "chain" else chain_ms
        row.update(ms=ms, gpu_ms=gpu_ms, x_floor=ms / floor, gpu_x_floor=gpu_ms / floor,
                   speedup_vs_chain=(chain_ms / ms) if chain_ms else None,
                   rel_err_vs_chain=((out.double() - reference.double()).norm() / reference.double().norm()).item(),
                   peak_mib=peak_memory_mib(step, device=device))
        print(f"  {row['stage']:>11} {row['dtype']:>4} {row['pass']:>7} {variant:>8}: {ms:8.4f} ms wall, "
              f"{gpu_ms:8.4f} ms device ({gpu_ms / floor:5.2f}x floor {floor:.4f} ms)", flush=True)
        rows.append(row)
    return rows
