import os

import torch

# As in tests/: without a GPU, Triton kernels run in its interpreter (set before triton is imported).
if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")
