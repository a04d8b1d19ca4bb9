"""SurGe operators: neighborhood attention of rank 1, 2 and 3 (NATTEN 0.21's ``na1d``/``na2d``/``na3d``), the fused NAD attention core, the fused NAD block tail
(proj + residual + MLP + residual), a whole NAD block in one op, the PGM loss.

Each op has one signature and several backends (``cuda``, ``triton``, ``torch`` and, for
neighborhood attention, ``natten``); ``backends()`` tells which can run on this machine and why not.
"""

from ._dispatch import BackendUnavailableError, device_time_only
from ._extension import build_info
from .na import na1d, na3d
from .na2d import na2d
from .na_unfused import *  # noqa: F401,F403  NATTEN 0.17's na{1,2,3}d_qk / _av and older names
from .na_unfused import __all__ as _UNFUSED
from .nad_block import NADBlockWeights, nad_block
from .pgm import occlusion_edges, pgm_loss
from .proj_residual_mlp import proj_residual_mlp
from .qknorm_rope import na2d_qknorm_rope

__version__ = "0.1.0"


_OPS = ("na2d", "na", "na_unfused", "qknorm_rope", "proj_residual_mlp", "nad_block", "pgm")


def _dispatchers():
    import importlib
    import importlib.util

    # ``surge_ops.na2d`` is the function here, so reach the op packages by their module names.
    found = []
    for op in _OPS:
        if importlib.util.find_spec(f"{__name__}.{op}") is not None:
            module = importlib.import_module(f"{__name__}.{op}.op")
            found += getattr(module, "dispatchers", None) or [module.dispatcher]  # na: na1d and na3d
    return found


def backends() -> dict[str, dict[str, str | None]]:
    """Op name -> backend name -> None if it can run on this machine, else the reason it cannot."""
    return {d.op: d.availability() for d in _dispatchers()}


__all__ = ["na1d", "na2d", "na3d", "na2d_qknorm_rope", "proj_residual_mlp", "nad_block", "NADBlockWeights", "pgm_loss", "occlusion_edges", "backends", "build_info", "BackendUnavailableError", "device_time_only", "__version__", *_UNFUSED]
