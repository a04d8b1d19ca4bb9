"""Autocast and the ops: the compute dtype the Linear-fusing ops take from it, and the region the
backends run in.

An op of ``surge_ops`` reads autocast once, at its call (``compute_dtype_of``: the Linear layers'
operand dtype of ``proj_residual_mlp`` and ``nad_block``), and its backends run outside it
(``outside_autocast``: ``OpDef``'s eager path, as inside the custom ops), so that every backend
computes the same whatever autocast is on, as the kernels do: a torch reference's matmuls under CPU
autocast would otherwise run in bf16 on fp32 inputs, where the op promises its inputs' precision.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _autocast_device_types() -> frozenset[str]:
    found = set()
    for device in ("cpu", "cuda", "xpu", "mps", "hpu", "mtia", "xla", "privateuseone"):
        try:
            if torch.amp.is_autocast_available(device):
                found.add(device)
        except RuntimeError:  # a device type this build does not know
            pass
    return frozenset(found)


# Looked up once, outside any traced code: torch.amp.is_autocast_available is a C builtin that
# torch.compile cannot trace in some releases (2.11 on the H100: a graph break at every NAD block, each
# block then its own frame, recompiled per width and module until the recompile limit ran it eagerly).
AUTOCAST_DEVICE_TYPES = _autocast_device_types()


def autocast_on(device_type: str) -> bool:
    return device_type in AUTOCAST_DEVICE_TYPES and torch.is_autocast_enabled(device_type)


def compute_dtype_of(attn: Tensor) -> torch.dtype:
    """The Linear layers' operand dtype: the autocast dtype inside an autocast region, else attn's."""
    device = attn.device.type
    if autocast_on(device):
        return torch.get_autocast_dtype(device)
    return attn.dtype


def outside_autocast(device_type: str, fn, *args):
    """``fn(*args)`` with autocast off on ``device_type`` (called as it is where autocast is off already)."""
    if autocast_on(device_type):
        with torch.autocast(device_type, enabled=False):
            return fn(*args)
    return fn(*args)
