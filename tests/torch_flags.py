"""torch's global flags, set for the length of a block and restored after it.

The backend flags (``torch.backends.cuda.matmul.allow_tf32``, ``torch.backends.cudnn.allow_tf32``, ...)
are ``__getattr__`` lookups or properties of module objects, not plain attributes: pytest's
``monkeypatch.setattr`` finds nothing to restore and its undo deletes the attribute, which fails
(pytest 9.2). Every test that changes such a flag goes through :func:`torch_flags`.
"""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def torch_flags(target, **flags):
    """``target.<name> = value`` for every keyword inside the block; the previous values after it,
    also when the block raises."""
    previous = {name: getattr(target, name) for name in flags}
    try:
        for name, value in flags.items():
            setattr(target, name, value)
        yield
    finally:
        for name, value in previous.items():
            setattr(target, name, value)
