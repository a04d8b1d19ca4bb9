"""The cached Triton launcher (``surge_ops/_launch.py``): its call signature is finer than anything
Triton specializes on, and on a stand-in H100 (``fake_gpu_launches.py``: kernels compiled for sm_90,
launches recorded) it hands Triton's launcher exactly what Triton's own path hands it, for every
Triton call site of the ops, after the autotuner picked a config other than its first."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest
import torch

from surge_ops import _launch
from surge_ops._triton import interpreting

from .test_triton_compiles_for_hopper import has_nvidia_backend

SCRIPT = pathlib.Path(__file__).with_name("fake_gpu_launches.py")
DESCRIPTOR = _launch._descriptor_type()


def key(*args, **kwargs):
    return _launch.signature(args, kwargs, DESCRIPTOR)


def test_signature_tells_apart_what_triton_specializes_on():
    t = torch.empty(64)
    assert key(t, 16) == key(torch.empty(64), 16)  # another tensor of the same kind: the same kernel
    assert key(t, 16) != key(t, 17)  # ints by value (Triton: == 1, % 16, 32 or 64 bits)
    assert key(t, 1) != key(t, True)  # True == 1 in Python, not to Triton
    assert key(t[1:], 16) != key(t, 16)  # 16-byte alignment of the data pointer
    assert key(t.half(), 16) != key(t, 16)
    assert key(t, 0.5) == key(t, 0.25) != key(t, 1)  # floats are fp32 arguments, never specialized
    assert key(t, BLOCK=16) != key(t, BLOCK=32) and key(t, A=1) != key(t, B=1)
    assert key(t, None) != key(t, 0)


def test_signature_keys_tensor_descriptors_by_layout_and_block():
    if DESCRIPTOR is None:
        pytest.skip("this triton has no host tensor descriptors")
    t = torch.empty(4, 8, 16)
    desc = lambda base, block: DESCRIPTOR(base, list(base.shape), list(base.stride()), block)  # noqa: E731
    assert key(desc(t, [1, 8, 16])) == key(desc(torch.empty(4, 8, 16), [1, 8, 16]))
    assert key(desc(t, [1, 8, 16])) != key(desc(t, [1, 4, 16]))
    assert key(desc(t, [1, 8, 16])) != key(desc(torch.empty(4, 8, 32)[..., :16], [1, 8, 16]))  # strides
    assert key(desc(t, [1, 8, 16])) != key(desc(t.half(), [1, 8, 16]))


def test_other_argument_types_take_tritons_path():
    with pytest.raises(_launch._Uncacheable):
        key((1, 2))
    with pytest.raises(_launch._Uncacheable):
        key(torch.empty(1), mask=torch.empty(1))  # keywords join the cached argument list: constants only


def test_keywords_are_keyed_by_value_floats_included():
    t = torch.empty(8)
    assert key(t, eps=1e-6) != key(t, eps=1e-5)  # a keyword is cached as given, so its value is the key


def test_launch_path_is_checked_and_restored():
    before = _launch.current_path()
    with _launch.launch_path("triton"):
        assert _launch.current_path() == "triton"
    assert _launch.current_path() == before
    with pytest.raises(ValueError, match="path must be one of"):
        with _launch.launch_path("fast"):
            pass


def test_a_bad_environment_value_names_the_variable():
    env = {**os.environ, "SURGE_TRITON_LAUNCH": "fast"}
    done = subprocess.run([sys.executable, "-c", "import surge_ops._launch"], env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode != 0 and "SURGE_TRITON_LAUNCH must be one of" in done.stderr


def test_kernels_are_wrapped_only_where_they_compile():
    from surge_ops.na2d import triton_kernels as tk

    assert isinstance(tk.na2d_fwd, _launch.CachedLauncher) == (not interpreting())


def fake_gpu(*groups: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    done = subprocess.run([sys.executable, str(SCRIPT), *groups], env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not has_nvidia_backend(), reason="needs triton's NVIDIA backend (ptxas) to compile for sm_90")
@pytest.mark.parametrize("group", ["na2d", pytest.param("blocks", marks=pytest.mark.slow),
                                   pytest.param("general", marks=pytest.mark.slow)])
def test_cached_launches_equal_tritons_on_a_stand_in_hopper(group):
    summary = fake_gpu(group)
    (result,) = summary["results"]
    assert result["launches"] >= 5 and result["kernels"] >= 5, result
    assert result["first_matches"] and result["again_matches"], result["mismatch"]
    triton_runs, first_runs, again_runs = result["jit_runs"]
    assert triton_runs == result["launches"] and first_runs <= triton_runs
    assert again_runs == 0  # every call site's kernel is a cached launcher, and every repeat a hit
    assert summary["autotuned_to_their_last_config"]  # the test saw a config other than the first
    if group == "na2d":
        probe = summary["alignment"]
        assert probe["matches"] and probe["handles_differ"], probe
        swap = summary["config_swap"]  # a forced tile (bench_na2d --tma-tiles) reaches the launcher
        assert swap["forced_matches"] and swap["changed"], swap


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("backend", ["triton", "triton-tma"])
def test_cached_launches_compute_what_tritons_path_computes_cuda(backend):
    import surge_ops

    if surge_ops.backends()["na2d"][backend] is not None:
        pytest.skip(surge_ops.backends()["na2d"][backend])
    g = torch.Generator(device="cuda").manual_seed(0)
    q, k, v = (torch.randn(2, 33, 40, 2, 64, device="cuda", dtype=torch.bfloat16, generator=g).requires_grad_()
               for _ in range(3))
    grad = torch.randn(2, 33, 40, 2, 64, device="cuda", dtype=torch.bfloat16, generator=g)
    results = {}
    for path in ("triton", "cached", "cached"):  # the second cached call is the cache hit
        with _launch.launch_path(path):
            out = surge_ops.na2d(q, k, v, 7, backend=backend)
            results.setdefault(path, []).append((out, *torch.autograd.grad(out, (q, k, v), grad)))
    for cached in results["cached"]:
        for got, want in zip(cached, results["triton"][0]):
            assert got.isfinite().all()
            torch.testing.assert_close(got, want)
