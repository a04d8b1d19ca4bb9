"""``surge_ops._dispatch``: automatic selection, and ``device_time_only`` (host-time refusals lifted
for captured work), on stand-in backends and on the three ops whose TMA main loop it concerns."""

from __future__ import annotations

import pytest
import torch

import surge_ops
from surge_ops import _dispatch
from surge_ops._backend import Backend
from surge_ops._checks import neighborhood
from surge_ops._dispatch import Dispatcher, HostTimeRefusal


class Stand(Backend):
    def __init__(self, name: str, auto: str | None = None):
        self.name, self.auto = name, auto

    def unavailable(self):
        return None

    def unsupported(self, *args):
        return None

    def auto_refusal(self, *args):
        return self.auto


def dispatcher_of(*backends) -> Dispatcher:
    d = Dispatcher("stand-in")
    for b in backends:
        d.register(b)
    return d


SLOW_HOST = HostTimeRefusal("more host time a call")


def test_a_host_time_refusal_counts_outside_device_time_only_and_not_inside():
    d = dispatcher_of(Stand("fast-device", SLOW_HOST), Stand("interpreted", "an interpreter"), Stand("plain"))
    assert d.select(None).name == "plain"
    assert d.explain()["fast-device"] == SLOW_HOST
    with surge_ops.device_time_only():
        assert d.select(None).name == "fast-device"
        assert d.explain() == {"fast-device": None, "interpreted": "an interpreter", "plain": None}
        with surge_ops.device_time_only(False):  # the normal ranking again, inside an enclosing block
            assert d.select(None).name == "plain"
        assert d.select(None).name == "fast-device"
    assert d.select(None).name == "plain"


def test_device_time_only_restores_the_ranking_after_an_error_and_checks_its_argument():
    d = dispatcher_of(Stand("fast-device", SLOW_HOST), Stand("plain"))
    with pytest.raises(KeyError):
        with surge_ops.device_time_only():
            raise KeyError("inside")
    assert _dispatch._device_time_only is False and d.select(None).name == "plain"
    with pytest.raises(TypeError, match="enabled must be a bool"):
        with surge_ops.device_time_only(1):
            pass
    assert _dispatch._device_time_only is False


def test_an_explicit_request_ignores_auto_refusals_either_way():
    d = dispatcher_of(Stand("plain"), Stand("fast-device", SLOW_HOST))
    assert d.select("fast-device").name == "fast-device"
    with surge_ops.device_time_only():
        assert d.select("plain").name == "plain"


def tma_calls():
    """(dispatcher, call args, the module whose ``interpreter_refusal`` the TMA backend consults) of the
    three ops with a TMA main loop, at shapes their TMA backends accept."""
    from surge_ops.na2d import op as na2d_op, triton as na2d_triton
    from surge_ops.nad_block import op as block_op, triton as block_triton
    from surge_ops.nad_block.reference import BlockConfig, NADBlockWeights
    from surge_ops.qknorm_rope import op as fused_op

    q = torch.randn(1, 8, 8, 2, 32, dtype=torch.bfloat16)
    nb = neighborhood(3, 1, False, (8, 8))
    qkv = torch.randn(1, 8, 8, 3 * 64, dtype=torch.bfloat16)
    params = [torch.ones(32), torch.zeros(32)] * 2
    x = torch.randn(1, 8, 8, 64, dtype=torch.bfloat16)
    weights = NADBlockWeights(*(torch.randn(*shape) for shape in block_shapes(64, 128, 32)))
    cfg = BlockConfig(2, nb, 1e-6, True, 32**-0.5, torch.bfloat16)
    return [(na2d_op.dispatcher, (q, q, q, nb, 1.0), na2d_triton),
            (fused_op.dispatcher, (qkv, params, 2, nb, 1e-6, True, 1.0), na2d_triton),
            (block_op.dispatcher, (x, weights, cfg), block_triton)]


def block_shapes(C: int, hidden: int, head_dim: int):
    from surge_ops.nad_block.op import expected_shapes

    return list(expected_shapes(C, hidden, head_dim).values())


@pytest.mark.parametrize("op", ["na2d", "na2d_qknorm_rope", "nad_block"])
def test_the_tma_main_loop_comes_first_inside_device_time_only_and_is_passed_over_outside(op, monkeypatch):
    """As if on a Hopper GPU (the TMA backends' machine and call checks answer yes, the interpreter
    refusal is off): backend=None takes triton-tma inside device_time_only only; outside, its reason is
    its host time (HOST_TIME)."""
    from surge_ops.na2d.triton_tma import HOST_TIME

    dispatcher, args, interpreter_module = dict(zip(["na2d", "na2d_qknorm_rope", "nad_block"], tma_calls()))[op]
    tma = dispatcher.get("triton-tma")
    monkeypatch.setattr(tma, "unavailable", lambda: None)
    monkeypatch.setattr(tma, "unsupported", lambda *a, **k: None)
    monkeypatch.setattr(interpreter_module, "interpreter_refusal", lambda t: None)
    assert dispatcher.names[0] == "triton-tma"
    assert dispatcher.explain(*args)["triton-tma"] == HOST_TIME
    assert dispatcher.select(None, *args).name != "triton-tma"
    with surge_ops.device_time_only():
        assert dispatcher.explain(*args)["triton-tma"] is None
        assert dispatcher.select(None, *args).name == "triton-tma"


def test_the_tma_backends_are_unavailable_where_triton_has_no_host_tensor_descriptors(monkeypatch):
    """An older Triton (no triton.tools.tensor_descriptor) must not be offered to a capture: every TMA
    backend says why, and backend=None never reaches it."""
    import importlib.util

    from surge_ops import _triton

    real = importlib.util.find_spec
    if real("triton") is None:
        pytest.skip("triton is not installed")
    monkeypatch.setattr(_triton, "triton_unavailable", lambda: None)
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "triton.tools.tensor_descriptor" else real(name, *a))
    assert "no host tensor descriptors" in _triton.tma_refusal_here()
    monkeypatch.setattr(importlib.util, "find_spec", real)
    if real("triton.tools.tensor_descriptor") is not None:
        assert _triton.tma_refusal_here() is None  # this triton has them
    monkeypatch.setattr(_triton, "tma_unavailable", lambda: "no descriptors here")
    from surge_ops.na2d import triton_tma as na2d_tma
    from surge_ops.nad_block import triton_tma as block_tma

    monkeypatch.setattr(na2d_tma, "tma_unavailable", _triton.tma_unavailable)
    monkeypatch.setattr(block_tma, "tma_unavailable", _triton.tma_unavailable)
    from surge_ops.qknorm_rope import triton_tma as fused_tma

    monkeypatch.setattr(fused_tma, "tma_unavailable", _triton.tma_unavailable)
    for dispatcher, args, _ in tma_calls():
        assert dispatcher.get("triton-tma").unavailable() == "no descriptors here"
        with surge_ops.device_time_only():
            assert dispatcher.explain(*args)["triton-tma"] == "no descriptors here"


def test_a_host_time_refusal_skips_the_calls_own_checks_outside_device_time_only():
    """A backend refused for its host time whatever the call is passed over before its per-call checks
    run (they would cost the eager call host time for nothing); inside device_time_only they run."""
    checked = []

    class Fast(Backend):
        name = "fast-device"
        host_time = SLOW_HOST

        def unsupported(self, *args):
            checked.append(args)
            return None

    class Plain(Backend):
        name = "plain"

    d = Dispatcher("host-time-probe")
    d.register(Fast())
    d.register(Plain())
    assert d.select(None, 1).name == "plain" and checked == []
    assert d.explain(1)["fast-device"] == SLOW_HOST
    with surge_ops.device_time_only():
        assert d.select(None, 1).name == "fast-device" and checked == [(1,)]
