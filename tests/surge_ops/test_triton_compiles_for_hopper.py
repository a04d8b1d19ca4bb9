"""The Triton kernels compile for Hopper (sm_90) on a machine without a GPU, as a GPU would compile
them, and use the instructions they were written for.

The interpreter runs a kernel's Python, not Triton's compiler: a kernel can pass every CPU test and
still fail to compile (a plain global int read inside a kernel, a run-time value passed as a
constexpr: both seen here). ``hopper_compile.py`` compiles them with an explicit target (no GPU
needed) in a process without ``TRITON_INTERPRET`` and reads registers and local memory with the
``cuobjdump`` Triton ships. Checked: the TMA main loop's PTX holds warpgroup MMAs
(``wgmma.mma_async``) and bulk tensor copies (``cp.async.bulk.tensor``), and the configs the kernel
notes call spill-free use no local memory.
"""

from __future__ import annotations

import importlib.util
import json
import os
import pathlib
import subprocess
import sys

import pytest

SCRIPT = pathlib.Path(__file__).with_name("hopper_compile.py")


def has_nvidia_backend() -> bool:
    if importlib.util.find_spec("triton") is None:
        return False
    import triton

    return os.path.exists(os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "cuobjdump"))


pytestmark = pytest.mark.skipif(not has_nvidia_backend(), reason="needs triton's NVIDIA backend (ptxas, cuobjdump)")
ALL_TILES = [False, pytest.param(True, marks=pytest.mark.slow)]


def compiled(*families: str, all_tiles: bool) -> list[dict]:
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    args = [sys.executable, str(SCRIPT), *families] + (["--all-tiles"] if all_tiles else [])
    done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("all_tiles", ALL_TILES, ids=["first-tile", "every-tile"])
def test_tma_main_loop_compiles_to_wgmma_and_bulk_copies(all_tiles):
    results = compiled("tma", all_tiles=all_tiles)
    assert {r["kernel"] for r in results} == {"_na2d_fwd_tma_kernel", "_na2d_bwd_dq_tma_kernel",
                                             "_na2d_bwd_dkdv_tma_kernel"}
    for r in results:
        assert r["wgmma"] and r["bulk_copy"] and r["local"] == 0, r


@pytest.mark.parametrize("all_tiles", ALL_TILES, ids=["first-tile", "every-tile"])
def test_general_kernels_compile_without_spills_in_bf16(all_tiles):
    results = compiled("general-1", "general-2", "general-3", all_tiles=all_tiles)
    assert len({r["kernel"] for r in results}) == 4
    for r in results:
        assert r["local"] == 0, r


@pytest.mark.parametrize("all_tiles", ALL_TILES, ids=["first-tile", "every-tile"])
def test_block_kernel_with_tma_key_values_compiles_to_wgmma_and_bulk_copies(all_tiles):
    results = compiled("block-tma", all_tiles=all_tiles)
    assert results and {r["kernel"] for r in results} == {"nad_block_fwd"}
    for r in results:
        assert r["wgmma"] and r["bulk_copy"] and r["local"] == 0, r


@pytest.mark.parametrize("all_tiles", ALL_TILES, ids=["first-tile", "every-tile"])
def test_unfused_ops_kernels_compile_without_spills(all_tiles):
    results = compiled("unfused", all_tiles=all_tiles)
    assert len({r["kernel"] for r in results}) == 5
    for r in results:
        assert r["local"] == 0, r


def test_qk_norm_row_kernels_compile_without_spills():
    results = compiled("rows", all_tiles=False)
    assert {r["kernel"] for r in results} == {"_norm_rope_rows_kernel", "_norm_rope_rows_bwd_kernel",
                                             "_sum_partials_kernel"}
    for r in results:
        assert r["local"] == 0, r
