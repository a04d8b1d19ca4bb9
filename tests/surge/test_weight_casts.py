"""The decoders' cached weight casts (``surge.models.weight_casts``): bit-identical to autocast's own
casts, made once per weight version, refreshed in place when a weight changes, never in autograd's way.

Checked on the CPU under CPU autocast (bf16 and fp16); a CUDA graph reading the casts is checked on a
GPU (``cuda``-marked)."""

from __future__ import annotations

import collections
import copy
import gc

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

from surge.models import weight_casts
from surge.models.configs import tiny_config
from tests.seeding import fresh_seed


class CountCasts(TorchDispatchMode):
    """Counts the ``_to_copy`` ops by the shape cast (a plain mode: the cache still serves under it)."""

    def __init__(self):
        super().__init__()
        self.shapes = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.__name__.startswith("_to_copy"):
            self.shapes[tuple(args[0].shape)] += 1
        return func(*args, **(kwargs or {}))


def layers(generator: torch.Generator) -> list[tuple[nn.Module, nn.Module, torch.Tensor]]:
    """(cached layer, the torch layer with the same parameters, an input): odd sizes, batch > 1."""
    pairs = [
        (weight_casts.Linear(13, 7), nn.Linear(13, 7), torch.randn(3, 5, 13, generator=generator)),
        (weight_casts.Linear(6, 9, bias=False), nn.Linear(6, 9, bias=False), torch.randn(2, 6, generator=generator)),
        (weight_casts.Conv2d(5, 4, 3, padding=1, padding_mode="reflect"),
         nn.Conv2d(5, 4, 3, padding=1, padding_mode="reflect"), torch.randn(2, 5, 7, 9, generator=generator)),
        (weight_casts.ConvTranspose2d(4, 3, 2, stride=2), nn.ConvTranspose2d(4, 3, 2, stride=2),
         torch.randn(2, 4, 5, 3, generator=generator)),
    ]
    for cached, plain, _ in pairs:
        with torch.no_grad():
            for p in plain.parameters():
                p.normal_(generator=generator)
        cached.load_state_dict(plain.state_dict())
    return pairs


@pytest.fixture(autouse=True)
def empty_cache():
    weight_casts.clear()
    yield
    weight_casts.clear()


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_cached_layers_equal_autocast_bit_for_bit_and_cast_each_weight_once(dtype):
    generator = torch.Generator().manual_seed(fresh_seed())
    for cached, plain, x in layers(generator):
        with torch.no_grad(), torch.autocast("cpu", dtype=dtype):
            expected = plain(x)
            first = cached(x)
            with CountCasts() as counted:
                again = cached(x)
        assert expected.dtype == dtype
        torch.testing.assert_close(first, expected, rtol=0, atol=0)
        torch.testing.assert_close(again, expected, rtol=0, atol=0)
        # only the input (reflect-padded for that conv) is cast on a second call: the weight and bias
        # come from the cache
        weights = {tuple(p.shape) for p in cached.parameters()}
        assert sum(counted.shapes.values()) == 1 and not weights & set(counted.shapes), type(cached).__name__
        cast = weight_casts.autocast_weight
        with torch.no_grad(), torch.autocast("cpu", dtype=dtype):
            assert cast(cached.weight).dtype == dtype and cast(cached.weight) is cast(cached.weight)


def test_a_changed_weight_is_recast_in_place():
    generator = torch.Generator().manual_seed(fresh_seed())
    layer, plain, x = layers(generator)[0]
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        layer(x)
        cast = weight_casts.autocast_weight(layer.weight)
        layer.weight.mul_(-3.0)  # an in-place update: the weight's version moves on
        plain.weight.mul_(-3.0)
        torch.testing.assert_close(layer(x), plain(x), rtol=0, atol=0)
        assert weight_casts.autocast_weight(layer.weight) is cast  # the same tensor, new values
    new = {k: torch.randn(v.shape, generator=generator) for k, v in plain.state_dict().items()}
    layer.load_state_dict(new)
    plain.load_state_dict(new)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        torch.testing.assert_close(layer(x), plain(x), rtol=0, atol=0)


def test_new_storage_of_another_shape_gets_a_new_cast():
    layer = weight_casts.Linear(4, 3)
    x = torch.randn(2, 4)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        layer(x)
        layer.weight.data = torch.randn(5, 4)  # the same Parameter, new storage
        layer.bias.data = torch.randn(5)
        out = layer(x)
        expected = F.linear(x, layer.weight, layer.bias)  # autocast casts the fp32 weights itself
    assert out.shape == (2, 5)
    torch.testing.assert_close(out, expected, rtol=0, atol=0)


def test_training_casts_through_autocast_and_gradients_reach_the_fp32_weights():
    generator = torch.Generator().manual_seed(fresh_seed())
    for cached, plain, x in layers(generator):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert weight_casts.autocast_weight(cached.weight) is cached.weight
            (cached(x).float() ** 2).sum().backward()
            (plain(x).float() ** 2).sum().backward()
        for a, b in zip(cached.parameters(), plain.parameters()):
            assert a.grad is not None and a.grad.dtype == torch.float32
            torch.testing.assert_close(a.grad, b.grad, rtol=0, atol=0)
    assert weight_casts.cached_bytes() == 0


def test_a_frozen_weight_is_cached_while_gradients_flow_to_the_input():
    generator = torch.Generator().manual_seed(fresh_seed())
    for cached, plain, x in layers(generator):
        cached.requires_grad_(False)
        plain.requires_grad_(False)
        inputs = [x.clone().requires_grad_(True) for _ in range(2)]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            for _ in range(2):  # the second call reads the cached casts
                (cached(inputs[0]).float() ** 2).sum().backward()
                (plain(inputs[1]).float() ** 2).sum().backward()
            assert weight_casts.autocast_weight(cached.weight).dtype == torch.bfloat16
        torch.testing.assert_close(inputs[0].grad, inputs[1].grad, rtol=0, atol=0)
    assert weight_casts.cached_bytes() > 0


def test_the_weight_itself_outside_autocast_and_for_other_dtypes():
    cast = weight_casts.autocast_weight
    weight = nn.Parameter(torch.randn(4, 4))
    with torch.no_grad():
        assert cast(weight) is weight  # no autocast region
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert cast(None) is None
            half = nn.Parameter(torch.randn(4, 4, dtype=torch.float16))
            assert cast(half) is half  # autocast casts only fp32
            with torch.autocast("cpu", enabled=False):
                assert cast(weight) is weight
            with weight_casts.enabled(False):
                assert cast(weight) is weight
            assert cast(weight).dtype == torch.bfloat16
            plain = torch.randn(4, 4)
            assert cast(plain) is plain  # not a parameter: a computed weight is new at every call
    with pytest.raises(TypeError, match="on must be a bool"):
        weight_casts.set_enabled("yes")


def test_a_parametrized_weight_is_left_to_autocast():
    from torch.nn.utils import parametrize

    class Doubled(nn.Module):
        def forward(self, weight):
            return 2 * weight

    layer = weight_casts.Linear(6, 4)
    parametrize.register_parametrization(layer, "weight", Doubled())
    x = torch.randn(3, 6)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = layer(x)
        expected = F.linear(x, 2 * layer.parametrizations.weight.original, layer.bias)
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    assert weight_casts.cached_bytes() == 4 * 2  # the bias alone


def test_no_cast_is_cached_while_torch_compile_or_a_fake_tensor_mode_traces():
    from torch._subclasses.fake_tensor import FakeTensorMode

    layer = weight_casts.Linear(6, 4)
    x = torch.randn(2, 6)

    def forward(x):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return layer(x)

    with torch.no_grad():
        compiled = torch.compile(forward, backend="aot_eager", fullgraph=True)(x)
        assert weight_casts.cached_bytes() == 0
        torch.testing.assert_close(compiled, forward(x), rtol=0, atol=0)
        weight_casts.clear()
        with FakeTensorMode(allow_non_fake_inputs=True):
            with torch.autocast("cpu", dtype=torch.bfloat16):
                assert weight_casts.autocast_weight(layer.weight) is layer.weight
    assert weight_casts.cached_bytes() == 0


def test_a_cast_made_in_inference_mode_is_recast_outside_it():
    layer = weight_casts.Linear(5, 5)
    x = torch.randn(4, 5)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        layer(x)
    with torch.no_grad():
        layer.weight.add_(1.0)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            torch.testing.assert_close(layer(x), F.linear(x, layer.weight, layer.bias), rtol=0, atol=0)


def test_refresh_recasts_what_a_recording_saw():
    layer = weight_casts.Linear(7, 3)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        with weight_casts.recording() as used:
            layer(torch.randn(1, 7))
        assert len(used) == 2  # weight and bias
        cast = weight_casts.autocast_weight(layer.weight)
        pointer = cast.data_ptr()
        layer.weight.copy_(torch.randn(3, 7))
        weight_casts.refresh(used)  # what a graph replay does before it runs: no call to the layer
    assert cast.data_ptr() == pointer
    torch.testing.assert_close(cast, layer.weight.detach().bfloat16(), rtol=0, atol=0)


def test_casts_go_with_their_weights_and_with_module_moves():
    layer = weight_casts.Linear(64, 32)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        layer(torch.randn(1, 64))
    assert weight_casts.cached_bytes() == (64 * 32 + 32) * 2
    assert weight_casts.cached_bytes("cpu") == weight_casts.cached_bytes()
    layer.double()  # new storage: the casts go at once
    assert weight_casts.cached_bytes() == 0
    layer.float()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        layer(torch.randn(1, 64))
    twin = copy.deepcopy(layer)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        twin(torch.randn(1, 64))
    assert weight_casts.cached_bytes() == 2 * (64 * 32 + 32) * 2
    del layer, twin
    gc.collect()
    assert weight_casts.cached_bytes() == 0


@pytest.mark.parametrize("decoder", ["NAD", "ConvStackL"])
def test_decoders_give_autocast_s_output_and_cast_no_weight_after_the_first_call(decoder):
    from surge import SurGe

    torch.manual_seed(fresh_seed())
    model = SurGe.from_config(tiny_config(decoder)).eval()
    head = model.points_head
    if decoder == "NAD":
        head.set_attention(backend="torch")
    features = model.decoder_features(torch.rand(2, 3, 30, 36), 16)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        with weight_casts.enabled(False):
            expected = head.forward_channels_last(features)[-1]
        first = head.forward_channels_last(features)[-1]
        again = head.forward_channels_last(features)[-1]
        with CountCasts() as counted:  # (under a dispatch mode the surge_ops calls run as custom ops)
            head.forward_channels_last(features)
    torch.testing.assert_close(first, expected, rtol=0, atol=0)
    torch.testing.assert_close(again, expected, rtol=0, atol=0)
    layers = [m for m in head.modules() if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d))]
    assert layers and all(type(m).__module__ == weight_casts.__name__ for m in layers)
    weights = {tuple(p.shape) for m in layers for p in m.parameters(recurse=False)}
    recast = set(counted.shapes) & weights - {tuple(f.shape) for f in features}
    assert counted.shapes and not recast, f"weights cast again: {sorted(recast)}"


@pytest.mark.cuda
def test_a_graph_replay_reads_recast_weights_after_an_in_place_update():
    from surge.inference.graphs import CudaGraphCall

    torch.manual_seed(fresh_seed())
    layer = weight_casts.Linear(96, 80).cuda()
    x = torch.randn(17, 96, device="cuda")

    def forward(x):
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
            return layer(x)

    call = CudaGraphCall(forward, [x])
    torch.testing.assert_close(call([x]), forward(x), rtol=0, atol=0)
    with torch.no_grad():
        layer.weight.mul_(-2.0)
        layer.bias.add_(1.0)
    expected = F.linear(x.bfloat16(), layer.weight.bfloat16(), layer.bias.bfloat16())
    torch.testing.assert_close(call([x]), expected, rtol=0, atol=0)
