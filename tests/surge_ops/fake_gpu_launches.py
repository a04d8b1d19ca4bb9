"""Runs surge_ops' Triton call sites against a recording stand-in for an H100 and prints, as JSON, whether
the cached launcher (``surge_ops/_launch.py``) hands Triton's launcher exactly what Triton's own path
hands it. Run by test_launch.py in a process without TRITON_INTERPRET.

The stand-in is a Triton driver: kernels really compile for sm_90 (Triton's compiler and ptxas need no
GPU); loading a binary gives a handle unique to its bytes, and a launch records its grid, stream,
function handle and arguments instead of running. Nothing computes, so outputs are garbage and only
the launches are compared. CPU tensors reach the Triton backends because ``TRITON_INTERPRET=1`` is set
*after* the kernels were defined as compiled kernels (the backends' device checks read it per call).

    python tests/surge_ops/fake_gpu_launches.py na2d blocks general
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import torch  # noqa: E402
import triton  # noqa: E402
from triton.backends.compiler import GPUTarget  # noqa: E402
from triton.runtime.driver import driver  # noqa: E402
from triton.runtime.jit import JITFunction  # noqa: E402

STREAM = 7


class Recorder:
    def __init__(self):
        self.launches, self.handles, self.jit_runs = [], {}, 0


RECORD = Recorder()


class FakeUtils:
    def get_device_properties(self, device):
        return {"max_shared_mem": 232448, "multiprocessor_count": 132, "max_num_regs": 65536, "warpSize": 32,
                "sm_clock_rate": 1980000, "mem_clock_rate": 2619000, "mem_bus_width": 5120}

    def load_binary(self, name, binary, shared, device):
        handle = RECORD.handles.setdefault(hashlib.sha256(bytes(binary)).hexdigest(), len(RECORD.handles) + 1)
        return handle, handle, 64, 0, 1024  # module, function, registers, spills, max threads

    def unload_module(self, module):
        pass


class FakeLauncher:
    def __init__(self, src, metadata):
        pass

    def __call__(self, *args):
        RECORD.launches.append(args)


class FakeHopper:
    utils = FakeUtils()
    launcher_cls = FakeLauncher
    _bench_calls = itertools.count()

    def is_active(self):
        return True

    def get_current_target(self):
        return GPUTarget("cuda", 90, 32)

    def get_current_device(self):
        return 0

    def get_current_stream(self, device=None):
        return STREAM

    def get_active_torch_device(self):
        return torch.device("cpu")

    def get_device_interface(self):
        return torch.cpu

    def map_python_to_cpp_type(self, ty):
        return ty

    def get_benchmarker(self):
        # Each config benchmarked takes less time than the one before: the autotuner keeps its last config,
        # not its first, so a launch that ignored the autotuner's choice would show.
        def bench(fn, quantiles=None, **kwargs):
            fn()
            t = 1000.0 - next(self._bench_calls)
            return [t, t, t] if quantiles else t

        return bench

    def get_empty_cache_for_benchmark(self):
        return torch.empty(16)

    def clear_cache(self, cache):
        pass


def install() -> None:
    driver.set_active(FakeHopper())
    run = JITFunction.run

    def counting_run(self, *args, **kwargs):
        RECORD.jit_runs += 1
        return run(self, *args, **kwargs)

    JITFunction.run = counting_run


def launchers():
    """Every cached launcher the op modules define, importing them first."""
    import importlib

    from surge_ops._launch import CachedLauncher

    modules = ["surge_ops.na2d.triton_kernels", "surge_ops.na2d.tma_kernels", "surge_ops.nad_block.triton_kernels",
               "surge_ops.proj_residual_mlp.triton_kernels", "surge_ops.na.triton_kernels",
               "surge_ops.na_unfused.triton_kernels", "surge_ops.pgm._triton_kernels"]
    found = []
    for name in modules:
        module = importlib.import_module(name)
        for value in vars(module).values():
            for item in (value.values() if isinstance(value, dict) else [value]):
                if isinstance(item, CachedLauncher) and item not in found:
                    found.append(item)
    return found


def at_most_two_configs(found) -> None:
    """Two configs an autotuned kernel (the stand-in picks the second), to keep compiling short."""
    for launcher in found:
        if hasattr(launcher, "configs") and len(launcher.configs) > 2:
            launcher.configs = launcher.configs[:2]


# ---------------------------------------------------------------------------------------------
# workloads: public calls on fixed inputs (each builds them once; run() may call it many times)
# ---------------------------------------------------------------------------------------------


def fwd_bwd(fn, *leaves):
    out = fn()
    out = out[0] if isinstance(out, tuple) else out
    torch.autograd.grad(out, leaves, torch.ones_like(out))


def na2d_workload():
    import surge_ops

    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 12, 10, 2, 32, generator=g, dtype=torch.bfloat16).requires_grad_() for _ in range(3))
    qkv = torch.randn(1, 12, 10, 3 * 2 * 32, generator=g, dtype=torch.bfloat16).requires_grad_()
    norms = [torch.ones(32), torch.zeros(32), torch.ones(32), torch.zeros(32)]
    # a view one element in: its data pointer is not 16-byte aligned, which Triton specializes on
    flat = torch.randn(2 * 12 * 10 * 2 * 32 + 1, generator=g, dtype=torch.bfloat16)
    shifted = flat[1:].view(2, 12, 10, 2, 32)

    def run():
        fwd_bwd(lambda: surge_ops.na2d(q, k, v, 5, backend="triton"), q, k, v)
        fwd_bwd(lambda: surge_ops.na2d(q, k, v, (3, 5), dilation=(2, 1), backend="triton"), q, k, v)
        fwd_bwd(lambda: surge_ops.na2d(q, k, v, 5, backend="triton-tma"), q, k, v)
        fwd_bwd(lambda: surge_ops.na2d_qknorm_rope(qkv, *norms, heads=2, kernel_size=5, backend="triton"), qkv)
        surge_ops.na2d(shifted, shifted, shifted, 5, backend="triton")

    return run


def blocks_workload():
    import surge_ops

    g = torch.Generator().manual_seed(1)
    C, heads, hidden = 64, 2, 256

    def p(*shape):
        return (torch.randn(*shape, generator=g) * 0.1).requires_grad_()

    weights = surge_ops.NADBlockWeights(p(3 * C, C), p(3 * C), p(C // heads), p(C // heads), p(C // heads),
                                        p(C // heads), p(C, C), p(C), p(hidden, C), p(hidden), p(C, hidden), p(C))
    x = torch.randn(1, 12, 12, C, generator=g, dtype=torch.bfloat16).requires_grad_()
    attn = torch.randn(1, 12, 12, C, generator=g, dtype=torch.bfloat16).requires_grad_()
    tail = [weights.proj_weight, weights.proj_bias, weights.fc1_weight, weights.fc1_bias, weights.fc2_weight,
            weights.fc2_bias]

    def run():
        for backend in ("triton", "triton-tma"):
            surge_ops.nad_block(x.detach(), weights, heads=heads, kernel_size=5, backend=backend)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            fwd_bwd(lambda: surge_ops.proj_residual_mlp(attn, x, *tail, backend="triton"), attn, x)

    return run


def general_workload():
    import surge_ops

    g = torch.Generator().manual_seed(2)
    q1 = [torch.randn(2, 40, 2, 32, generator=g).requires_grad_() for _ in range(3)]
    q3 = [torch.randn(1, 6, 7, 5, 2, 16, generator=g).requires_grad_() for _ in range(3)]
    q2 = [torch.randn(1, 2, 9, 11, 16, generator=g).requires_grad_() for _ in range(3)]  # NATTEN 0.17's layout
    pred = torch.randn(2, 20, 24, 3, generator=g).requires_grad_()
    gt = torch.randn(2, 20, 24, 3, generator=g)
    valid = torch.rand(2, 20, 24, generator=g) > 0.2

    def run():
        fwd_bwd(lambda: surge_ops.na1d(*q1, 7, stride=2, backend="triton"), *q1)
        fwd_bwd(lambda: surge_ops.na3d(*q3, 3, backend="triton"), *q3)
        fwd_bwd(lambda: surge_ops.na2d_av(surge_ops.na2d_qk(*q2[:2], 3, backend="triton").softmax(-1), q2[2], 3,
                                          backend="triton"), *q2)
        fwd_bwd(lambda: surge_ops.pgm_loss(pred, gt, valid, backend="triton"), pred)

    return run


WORKLOADS = {"na2d": na2d_workload, "blocks": blocks_workload, "general": general_workload}


# ---------------------------------------------------------------------------------------------
# comparison
# ---------------------------------------------------------------------------------------------


def normalized(launch) -> list:
    """A launch's arguments with tensors as (dtype, shape, strides, alignment) and the launch-metadata
    slot dropped (a fresh object each call). The cached path passes the caller's arguments through
    and appends only constants, so which tensor goes where needs no check of its own."""
    from triton.tools.tensor_descriptor import TensorDescriptor

    def norm(a):
        if isinstance(a, torch.Tensor):
            return ["tensor", str(a.dtype), list(a.shape), list(a.stride()), a.data_ptr() % 16]
        if isinstance(a, TensorDescriptor):
            return ["descriptor", norm(a.base), list(a.shape), list(a.strides), list(a.block_shape)]
        if isinstance(a, (int, float, str, bool)) or a is None:
            return a
        return type(a).__name__

    grid, stream, function = launch[:3], launch[3], launch[4]
    return [list(grid), stream, function, *[norm(a) for a in launch[7:]]]


def record(run, path: str):
    from surge_ops._launch import launch_path

    RECORD.launches.clear()
    before = RECORD.jit_runs
    with launch_path(path):
        run()
    return [normalized(launch) for launch in RECORD.launches], RECORD.jit_runs - before


def alignment_probe() -> dict:
    """An input 2 bytes off 16-byte alignment compiles another kernel; the cached path keeps the two apart."""
    import surge_ops

    flat = torch.randn(1 * 8 * 8 * 1 * 32 + 1, dtype=torch.bfloat16)
    aligned, shifted = flat[:-1].view(1, 8, 8, 1, 32), flat[1:].view(1, 8, 8, 1, 32)
    calls = lambda: [surge_ops.na2d(t, t, t, 3, backend="triton") for t in (aligned, shifted, aligned)]  # noqa: E731
    calls()
    want, _ = record(calls, "triton")
    got, _ = record(calls, "cached")
    return {"matches": got == want, "handles_differ": want[0][2] == want[2][2] != want[1][2]}


def config_swap_probe() -> dict:
    """What ``bench_na2d.py --tma-tiles`` does: assign an autotuned kernel's ``configs`` (and ``cache``)
    to force one tile. The cached launcher must forget the config it cached and launch the forced one."""
    import surge_ops
    from surge_ops.na2d import triton_kernels as tk

    q = torch.randn(1, 12, 12, 2, 32, dtype=torch.bfloat16)
    call = lambda: surge_ops.na2d(q, q, q, 5, backend="triton")  # noqa: E731
    call()
    before, _ = record(call, "cached")
    saved = tk.na2d_fwd.configs, dict(tk.na2d_fwd.cache)
    tk.na2d_fwd.configs, tk.na2d_fwd.cache = [saved[0][0]], {}
    try:
        forced, _ = record(call, "cached")
        want, _ = record(call, "triton")
    finally:
        tk.na2d_fwd.configs, tk.na2d_fwd.cache = saved
    return {"forced_matches": forced == want, "changed": forced != before}


def main(groups) -> None:
    install()
    found = launchers()
    at_most_two_configs(found)
    os.environ["TRITON_INTERPRET"] = "1"  # lets CPU tensors reach the (compiled) Triton backends
    results = []
    for group in groups:
        run = WORKLOADS[group]()
        run()  # compiles and autotunes everything once
        triton_path, triton_jit = record(run, "triton")
        for launcher in found:
            launcher.forget()
        first, first_jit = record(run, "cached")
        again, again_jit = record(run, "cached")
        results.append({
            "group": group, "launches": len(triton_path), "first_matches": first == triton_path,
            "again_matches": again == triton_path, "jit_runs": [triton_jit, first_jit, again_jit],
            "kernels": len({launch[2] for launch in triton_path}),
            "mismatch": next(([i, a, b] for i, (a, b) in enumerate(zip(again, triton_path)) if a != b), None),
        })
    alignment = alignment_probe() if "na2d" in groups else None
    swap = config_swap_probe() if "na2d" in groups else None
    chose = [launcher.fn.__name__ for launcher in found if hasattr(launcher, "configs") and len(launcher.configs) > 1
             and getattr(launcher, "best_config", None) is launcher.configs[-1]]
    print(json.dumps({"results": results, "autotuned_to_their_last_config": chose, "alignment": alignment, "config_swap": swap,
                      "triton": triton.__version__}))


if __name__ == "__main__":
    main(sys.argv[1:] or list(WORKLOADS))
