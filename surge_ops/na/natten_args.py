"""NATTEN 0.21's performance keywords and backend names, as ``surge_ops.na1d`` / ``na2d`` / ``na3d`` accept them.

None of them changes a result. Our kernels have no counterpart for NATTEN's tile shapes, KV splits,
schedules or persistence (the Triton kernels autotune their tiles, the CUDA kernels have one), so
they are checked the way NATTEN checks them where that is cheap, then passed on only to the
``natten`` backend, which gives them to natten as they came. NATTEN's backend names map to ours
(docs/ops.md): its compiled-kernel names to our fastest kernel for the call, ``"flex-fna"`` to the
``natten`` backend running natten's flex attention; where ours cannot run the call, to what
``backend=None`` picks, with a warning.
"""

from __future__ import annotations

import torch

from .. import _validation as check
from .._dispatch import logger
from .._validation import InvalidType, InvalidValue

# NATTEN's neighborhood-attention backends: its compiled kernels (-> our kernels, fastest first) and
# torch's flex attention (-> the natten backend with natten's backend="flex-fna").
NATTEN_KERNEL_NAMES = ("cutlass-fna", "hopper-fna", "blackwell-fna")
NATTEN_FLEX_NAME = "flex-fna"
NATTEN_NAMES = (*NATTEN_KERNEL_NAMES, NATTEN_FLEX_NAME)
# natten.attention's backends (attention_kwargs["backend"]) and kernel schedules.
FMHA_BACKENDS = ("cutlass-fmha", "hopper-fmha", "blackwell-fmha", "flex-fmha")
KERNEL_SCHEDULES = ("non", "coop", "pp")
# natten.attention's keywords that attention_kwargs may set (na sets query, key, value, is_causal, scale
# and return_lse itself).
ATTENTION_KEYWORDS = {
    "backend": None, "q_tile_size": None, "kv_tile_size": None, "backward_q_tile_size": None,
    "backward_kv_tile_size": None, "backward_kv_splits": None, "backward_use_pt_reduction": False,
    "run_persistent_kernel": True, "kernel_schedule": None, "torch_compile": False,
}


def tile_shape(name: str, value, rank: int):
    """None or ``rank`` ints >= 1 (NATTEN's tile shapes and KV splits are per-axis tuples)."""
    if value is None:
        return None
    try:
        return check.sequence(name, value, check.at_least(1), length=rank)
    except (InvalidType, InvalidValue):
        raise InvalidValue(name, f"must be None or a tuple of {rank} ints >= 1", value) from None


def kernel_schedule(name: str, value):
    """None, ``"non"``, ``"coop"``, ``"pp"`` or natten's ``KernelSchedule`` (NATTEN's check_kernel_schedule)."""
    if value is None or type(value).__name__ == "KernelSchedule":
        return value
    return check.choice(name, value, KERNEL_SCHEDULES)


def together(first: str, a, second: str, b) -> None:
    if (a is None) != (b is None):
        raise InvalidValue(f"{first} and {second}", "must be given together or not at all (NATTEN's rule)",
                           shown=f"{first}={a!r}, {second}={b!r}")


def attention_kwargs(value) -> dict:
    """natten.attention's performance keywords (for the additional keys/values part in NATTEN)."""
    check.mapping("attention_kwargs", value)
    for key, item in value.items():
        name = f"attention_kwargs.{key}"
        if key not in ATTENTION_KEYWORDS:
            allowed = ", ".join(ATTENTION_KEYWORDS)
            raise InvalidValue(name, f"is not a keyword natten.attention takes here (one of {allowed})", item)
        if key == "backend":
            check.optional(check.choice, name, item, FMHA_BACKENDS)
        elif key == "kernel_schedule":
            kernel_schedule(name, item)
        elif isinstance(ATTENTION_KEYWORDS[key], bool):
            check.boolean(name, item)
        else:
            check.optional(check.integer_at_least, name, item, 1)
    return value


def options(rank: int, attention_kwargs_, q_tile_shape, kv_tile_shape, backward_q_tile_shape,
            backward_kv_tile_shape, backward_kv_splits, backward_use_pt_reduction, run_persistent_kernel,
            kernel_schedule_, torch_compile) -> dict:
    """Checks NATTEN's performance keywords; returns those not at their defaults, by name."""
    given = {
        "q_tile_shape": tile_shape("q_tile_shape", q_tile_shape, rank),
        "kv_tile_shape": tile_shape("kv_tile_shape", kv_tile_shape, rank),
        "backward_q_tile_shape": tile_shape("backward_q_tile_shape", backward_q_tile_shape, rank),
        "backward_kv_tile_shape": tile_shape("backward_kv_tile_shape", backward_kv_tile_shape, rank),
        "backward_kv_splits": tile_shape("backward_kv_splits", backward_kv_splits, rank),
        "backward_use_pt_reduction": check.boolean("backward_use_pt_reduction", backward_use_pt_reduction),
        "run_persistent_kernel": check.boolean("run_persistent_kernel", run_persistent_kernel),
        "kernel_schedule": kernel_schedule("kernel_schedule", kernel_schedule_),
        "torch_compile": check.boolean("torch_compile", torch_compile),
        "attention_kwargs": None if attention_kwargs_ is None else attention_kwargs(attention_kwargs_),
    }
    together("q_tile_shape", q_tile_shape, "kv_tile_shape", kv_tile_shape)
    together("backward_q_tile_shape", backward_q_tile_shape, "backward_kv_tile_shape", backward_kv_tile_shape)
    defaults = {"backward_use_pt_reduction": False, "run_persistent_kernel": True, "torch_compile": False}
    return {name: value for name, value in given.items() if value is not None and value != defaults.get(name)}


def ignored(op: str, backend: str, given: dict) -> None:
    """Records (at debug level, logger ``surge_ops``) the NATTEN keywords the chosen backend has no
    counterpart for."""
    if not torch.compiler.is_compiling():
        logger.debug("%s: backend %r has no counterpart for NATTEN's %s; ignored", op, backend, ", ".join(given))
