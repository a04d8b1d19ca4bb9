"""Every autotuned Triton kernel of surge_ops can keep its tuning results on disk.

With ``TRITON_CACHE_AUTOTUNING=1`` Triton writes each kernel's autotuning key as JSON; a key holding a
``tl`` dtype raises ``TypeError`` on the first call, on the GPU only (the interpreter has one config and
never tunes). The test builds each key as Triton's autotuner does, from the arguments the backends
really pass, and encodes it."""

from __future__ import annotations

import json
import sys

import pytest
import torch

import surge_ops
from surge_ops.na2d import triton as na2d_triton

pytestmark = pytest.mark.skipif(
    na2d_triton.triton_unavailable() is not None, reason=str(na2d_triton.triton_unavailable())
)

KERNEL_MODULES = ("surge_ops.na2d.triton_kernels", "surge_ops.na2d.tma_kernels", "surge_ops.na.triton_kernels",
                  "surge_ops.na_unfused.triton_kernels", "surge_ops.proj_residual_mlp.triton_kernels",
                  "surge_ops.nad_block.triton_kernels")


def autotuned_kernels() -> dict[str, object]:
    """name -> Autotuner of every module-level autotuned kernel (and of dicts of them, one per rank)."""
    from triton.runtime.autotuner import Autotuner

    found = {}
    for module in KERNEL_MODULES:
        __import__(module)
        for attr, value in vars(sys.modules[module]).items():
            if isinstance(value, Autotuner):
                found[f"{module}.{attr}"] = value
            elif isinstance(value, dict):
                found.update({f"{module}.{attr}[{k}]": v for k, v in value.items() if isinstance(v, Autotuner)})
    return found


@pytest.fixture
def tuning_keys(monkeypatch):
    """kernel name -> the keys its calls would tune under, each checked to encode as JSON."""
    from triton.runtime.autotuner import Autotuner

    names = {id(kernel): name for name, kernel in autotuned_kernels().items()}
    seen: dict[str, list] = {}
    original = Autotuner.run

    def run(self, *args, **kwargs):
        named = {**dict(zip(self.arg_names, args)), **kwargs}
        named = {k: v for k, v in named.items() if k in self.arg_names}
        # Triton's key: the named arguments, then the dtype of every argument that has one.
        key = [named[k] for k in self.keys if k in named]
        key += [str(v.dtype) for v in named.values() if hasattr(v, "dtype")]
        try:
            json.dumps(key)
        except TypeError as error:
            raise AssertionError(f"{names.get(id(self), self)}: autotuning key {key} is not JSON: {error}") from None
        seen.setdefault(names.get(id(self), repr(self)), []).append(key)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Autotuner, "run", run)
    return seen


def block_tail_weights(C: int, hidden: int, dtype: torch.dtype, device: str) -> list[torch.Tensor]:
    shapes = [(C, C), (C,), (hidden, C), (hidden,), (C, hidden), (C,)]
    return [(torch.randn(shape, device=device) * 0.1).to(dtype).requires_grad_() for shape in shapes]


# On a GPU the autotuner really tunes (and, with TRITON_CACHE_AUTOTUNING=1, writes the key); on the CPU
# the interpreter runs one config, and the key is still built and encoded here.
DEVICES = ["cuda" if torch.cuda.is_available() else "cpu"]


@pytest.mark.parametrize("device", [pytest.param(d, marks=[pytest.mark.cuda] if d == "cuda" else []) for d in DEVICES])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_every_autotuning_key_encodes_as_json(tuning_keys, dtype, device):
    def randn(*shape):
        return torch.randn(*shape, dtype=dtype, device=device, requires_grad=True)

    q, k, v = randn(1, 6, 7, 2, 16), randn(1, 6, 7, 2, 16), randn(1, 6, 7, 2, 16)
    surge_ops.na2d(q, k, v, 3, backend="triton").sum().backward()

    qkv = randn(1, 6, 7, 3 * 2 * 16)
    norms = [torch.ones(16, dtype=dtype, device=device, requires_grad=True) for _ in range(4)]
    surge_ops.na2d_qknorm_rope(qkv, *norms, heads=2, kernel_size=3, backend="triton").sum().backward()

    attn, x = randn(2, 5, 16), randn(2, 5, 16)
    weights = block_tail_weights(16, 32, dtype, device)
    surge_ops.proj_residual_mlp(attn, x, *weights, backend="triton").sum().backward()

    block_in = randn(1, 5, 6, 32)
    block = block_tail_weights(32, 128, dtype, device)
    block = [randn(96, 32), randn(96), *norms, *block]
    surge_ops.nad_block(block_in, block, heads=2, kernel_size=3, backend="triton").sum().backward()
    if dtype != torch.float32 or device == "cpu":  # the TMA main loop takes 16-bit (and TF32) inputs on a GPU
        surge_ops.na2d(q, k, v, 3, backend="triton-tma").sum().backward()
        surge_ops.nad_block(block_in, block, heads=2, kernel_size=3, backend="triton-tma").sum()

    # the general kernels, every rank (stride and additional tokens), and NATTEN 0.17's unfused ops
    extra = randn(1, 3, 2, 16)
    surge_ops.na1d(randn(1, 9, 2, 16), randn(1, 9, 2, 16), randn(1, 9, 2, 16), 3, stride=2, additional_keys=extra,
                   additional_values=randn(1, 3, 2, 16), backend="triton").sum().backward()
    surge_ops.na2d(q, k, v, 3, 2, backend="triton").sum().backward()
    volume = [randn(1, 4, 5, 6, 2, 16) for _ in range(3)]
    surge_ops.na3d(*volume, 3, backend="triton").sum().backward()
    heads_first = [randn(1, 2, 6, 7, 16) for _ in range(3)]
    rpb = randn(2, 5, 5)
    weights = surge_ops.na2d_qk(heads_first[0], heads_first[1], 3, rpb=rpb, backend="triton").softmax(-1)
    surge_ops.na2d_av(weights, heads_first[2], 3, backend="triton").sum().backward()

    # every autotuned kernel ran (a new one is covered by this test only once it runs here)
    assert set(tuning_keys) == set(autotuned_kernels()), set(autotuned_kernels()) - set(tuning_keys)
