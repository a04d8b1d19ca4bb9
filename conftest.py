import os

import torch

# Triton decides at import time whether to interpret: without a GPU, every test (tests/ and the small
# benchmarks in benchmarks/) runs its kernels on the CPU in Triton's interpreter.
if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")
