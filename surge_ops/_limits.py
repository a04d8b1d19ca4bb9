"""The one table of the kernels' limits: Python reads it here, the CUDA sources from
``csrc/common/limits.h``, which ``tools/gen_limits.py`` writes from this file (``setup.py`` regenerates
it before compiling; ``tests/surge_ops/test_limits.py`` fails when the committed header is not what the
generator writes), so the two cannot drift.

Plain values only (no torch): the generator loads this file on its own.
"""

# The largest kernel_size per axis of the na2d kernels (CUDA and Triton) and of nad_block's Triton
# kernel (one query's scores live in registers).
MAX_KERNEL = 13

# Head dims each kernel family is compiled for.
NA2D_HEAD_DIMS = (16, 32, 64, 128)  # na2d: CUDA (forward, backward) and Triton
QKNORM_ROPE_CUDA_HEAD_DIMS = (32, 64, 128)  # na2d_qknorm_rope's CUDA row passes (D / 8 threads a row)

# Block widths (channels C) of the Triton kernels of the block tail and of the whole block.
TRITON_BLOCK_WIDTHS = (16, 32, 64, 128, 256)

# CUDA launch grids: the y and z dimensions (batch and heads) hold at most this many blocks.
MAX_GRID = 65535

# The CUDA kernels' 16-byte vector accesses: a tensor they read in place starts on this many bytes and
# every stride but the last (1) is a multiple of it; others are copied first.
ALIGNMENT_BYTES = 16

# log2(e): the kernels' softmax runs in base 2 (scores times scale * LOG2E).
LOG2E = 1.4426950408889634
