"""torch's global flags, set for the length of a block and restored after it.

The backend flags (``torch.backends.cuda.matmul.allow_tf32``, ``torch.backends.cudnn.allow_tf32``, ...)
are ``__getattr__`` lookups or properties of module objects, not plain attributes: pytest's
``monkeypatch.setattr`` finds nothing to restore and its undo deletes the attribute, which fails
(pytest 9.2). Every test that changes such a flag goes through :func:`torch_flags`.
"""

from __future__ import annotations

import contextlib

import torch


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


def untraceable_autocast_probe(monkeypatch) -> None:
    """Replaces ``torch.amp.is_autocast_available`` by a function torch.compile refuses to trace, as
    torch 2.11's compile treats the builtin: code that calls it while tracing then breaks the graph
    (an error under ``fullgraph=True``) on every torch release, not only on the ones that cannot trace it."""
    monkeypatch.setattr(torch.amp, "is_autocast_available", torch.compiler.disable(lambda device_type: True))
