"""Neighborhood attention of rank 1, 2 and 3 (``na1d``, ``na3d`` here; ``na2d`` in ``surge_ops.na2d``, which
owns the 2-D kernels): NATTEN 0.21's signature, the rank-generic torch reference and the backends
every rank shares."""

from .op import na1d, na3d

__all__ = ["na1d", "na3d"]
