"""The ``torch`` (reference) and ``natten`` backends of ``na2d``: those every rank shares
(``surge_ops/na/backends.py``, where the backend interface is described)."""

from ..na.backends import NATTEN_DTYPES, NattenBackend, TorchBackend, natten_backends

__all__ = ["NATTEN_DTYPES", "NattenBackend", "TorchBackend", "natten_backends"]
