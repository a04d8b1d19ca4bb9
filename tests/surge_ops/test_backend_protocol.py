"""The typed backend interface (surge_ops/_backend.py): every registered backend has every member the
dispatcher and the ops call (nothing probes for one), and the tests' one allocation poisoning."""

from __future__ import annotations

import pytest
import torch

import surge_ops
from surge_ops import _backend, _dispatch

from .kernel_checks import poisoned_allocations


def test_every_registered_backend_has_the_whole_interface():
    for dispatcher in surge_ops._dispatchers():
        for name in dispatcher.names:
            backend = dispatcher.get(name)
            assert backend.name == name
            for member in (*_backend.REQUIRED, *_backend.OPTIONAL):
                assert hasattr(backend, member), (dispatcher.op, name, member)
            runs_in_custom_op, delegates = backend.forward is not None, backend.delegate is not None
            assert not (runs_in_custom_op and delegates), (dispatcher.op, name)
            # a backend that does neither is a placeholder for a kernel not written yet, never available
            assert runs_in_custom_op or delegates or "have no" in backend.unavailable(), (dispatcher.op, name)
            assert callable(backend.auto_refusal)


def test_register_checks_the_required_members_and_gives_a_stub_the_defaults():
    class Stub:
        name = "stub"

        def unavailable(self):
            return None

        def unsupported(self, *args):
            return None

    dispatcher = _dispatch.Dispatcher("toy")
    stub = dispatcher.register(Stub())
    assert stub.auto_refusal(1, 2) is None and stub.delegate is None and stub.forward is None
    assert dispatcher.select(None, 1).name == "stub"

    class NoChecks:
        name = "bare"

    with pytest.raises(TypeError, match="no unavailable, unsupported"):
        dispatcher.register(NoChecks())
    with pytest.raises(ValueError, match="registered twice"):
        dispatcher.register(Stub())


def test_the_base_backend_refuses_nothing_and_delegates_nothing():
    class Kernel(_backend.Backend):
        name = "kernel"

        def forward(self, x):
            return x

    kernel = Kernel()
    assert kernel.unavailable() is None and kernel.unsupported(1) is None and kernel.auto_refusal(1) is None
    assert kernel.delegate is None and kernel.backward is None and kernel.forward(3) == 3


def test_poisoned_allocations_nan_fill_python_and_aten_allocations_and_restore_torch():
    before = (torch.are_deterministic_algorithms_enabled(), torch.utils.deterministic.fill_uninitialized_memory)
    with poisoned_allocations():
        assert torch.empty(64).isnan().all()
        assert torch.ops.aten.empty.memory_format([64]).isnan().all()  # what at::empty gives the extension
        assert (torch.empty(8, dtype=torch.int32) == torch.iinfo(torch.int32).max).all()
    assert (torch.are_deterministic_algorithms_enabled(), torch.utils.deterministic.fill_uninitialized_memory) == before
