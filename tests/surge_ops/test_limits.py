"""One table of the kernels' limits (surge_ops/_limits.py): the CUDA sources' generated header is what
the table gives, and the Python backends read the table, not copies of it."""

from __future__ import annotations

import importlib.util
import pathlib

import surge_ops
from surge_ops import _limits

ROOT = pathlib.Path(__file__).resolve().parents[2]


def generator():
    spec = importlib.util.spec_from_file_location("gen_limits", ROOT / "tools" / "gen_limits.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_committed_header_is_what_the_table_generates():
    gen = generator()
    assert gen.HEADER.read_text() == gen.header_text(), "run python tools/gen_limits.py and commit csrc/common/limits.h"
    assert gen.main(["--check"]) == 0


def test_the_header_follows_a_change_of_the_table():
    gen = generator()

    class Changed:
        MAX_KERNEL, NA2D_HEAD_DIMS, QKNORM_ROPE_CUDA_HEAD_DIMS = 15, (32, 64), (64,)
        MAX_GRID, ALIGNMENT_BYTES, LOG2E = 1024, 32, _limits.LOG2E

    text = gen.header_text(Changed)
    for line in ("constexpr int kMaxKernel = 15;", "std::integer_sequence<int, 32, 64>;",
                 "std::integer_sequence<int, 64>;", "constexpr int kMaxGrid = 1024;", "constexpr int kAlignmentBytes = 32;",
                 "constexpr float kLog2e = 1.4426950408889634f;"):
        assert line in text


def test_no_csrc_file_writes_out_a_limit_of_the_table():
    """The values live in limits.h only (a literal elsewhere would drift from the table)."""
    header = ROOT / "csrc" / "common" / "limits.h"
    for source in (ROOT / "csrc").rglob("*"):
        if source.suffix not in (".cu", ".cuh", ".h", ".cpp") or source == header:
            continue
        text = source.read_text()
        for literal in ("1.4426950408889634", "65535", "dispatch_head_dim<", "kMaxKernel = 1"):
            assert literal not in text, (source.name, literal)


def test_python_backends_read_the_table():
    from surge_ops.na2d import cuda as na2d_cuda, triton as na2d_triton, triton_kernels
    from surge_ops.nad_block import triton as block_triton
    from surge_ops.proj_residual_mlp import triton as tail_triton
    from surge_ops.qknorm_rope import cuda as fused_cuda

    assert na2d_cuda.MAX_KERNEL is na2d_triton.MAX_KERNEL is block_triton.MAX_KERNEL is _limits.MAX_KERNEL
    assert na2d_cuda.HEAD_DIMS is na2d_triton.HEAD_DIMS is _limits.NA2D_HEAD_DIMS
    assert fused_cuda.HEAD_DIMS is _limits.QKNORM_ROPE_CUDA_HEAD_DIMS
    assert na2d_cuda.MAX_GRID is _limits.MAX_GRID
    assert tail_triton.WIDTHS is block_triton.WIDTHS is _limits.TRITON_BLOCK_WIDTHS
    assert triton_kernels.LOG2E is _limits.LOG2E and triton_kernels.LOG2E_C.value == _limits.LOG2E
    assert "1.4426950408889634" not in pathlib.Path(triton_kernels.__file__).read_text()
    assert surge_ops  # the package imports with the table
