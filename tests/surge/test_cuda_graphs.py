"""CUDA graphs in ``SurGe.infer``: keys, the cache of captures, token-grid buckets (on the CPU, with the
eager stand-in of a capture), and graph replay against eager on a GPU (``cuda``-marked)."""

from __future__ import annotations

import copy
import math
import random
import warnings

import pytest
import torch

import surge_ops
from surge import SurGe
from surge.inference import GraphCache, bucket_aspect_ratio, capture_eagerly, graph_key
from surge.inference.buckets import BUCKETS_PER_OCTAVE
from surge.models.configs import tiny_config
from surge.models.encoder import token_grid


def tiny_model(device="cpu") -> SurGe:
    model = SurGe.from_config(tiny_config()).eval().to(device)
    model.points_head.set_attention(backend="torch" if device == "cpu" else None)
    return model


def eager_cache(capacity: int = 16) -> GraphCache:
    return GraphCache(capture=capture_eagerly, capacity=capacity, devices=("cpu",))


def captured(cache: GraphCache) -> dict[str, int]:
    """Captures by function: ``infer`` captures its encoder + decoder and its focal / shift solve."""
    names = [key.settings[0] for key in cache.keys()]
    return {name: names.count(name) for name in sorted(set(names))}


# -------------------------------------------------------------------------------------------- keys


def test_graph_key_is_the_input_signature_and_the_settings():
    a = torch.zeros(2, 3, 4)
    key = graph_key([a, torch.zeros(5)], ("bf16",))
    assert key == graph_key([torch.ones(2, 3, 4), torch.ones(5)], ("bf16",))  # values do not matter
    assert key != graph_key([torch.zeros(2, 3, 5), torch.zeros(5)], ("bf16",))  # shape
    assert key != graph_key([a.transpose(1, 2).contiguous().transpose(1, 2), torch.zeros(5)], ("bf16",))  # strides
    assert key != graph_key([a.double(), torch.zeros(5)], ("bf16",))  # dtype
    assert key != graph_key([a, torch.zeros(5)], ("fp32",))  # settings
    assert key != graph_key([torch.zeros(5), a], ("bf16",))  # order


# ------------------------------------------------------------------------------------------- cache


def test_cache_captures_once_per_signature_and_replays_with_new_values():
    calls = []

    def fn(x, y):
        calls.append(x.shape)
        return x * 2 + y.sum()

    cache = eager_cache()
    for shape in [(3, 4), (3, 4), (5,), (3, 4), (5,)]:
        x, y = torch.randn(shape), torch.randn(7)
        torch.testing.assert_close(cache.run(fn, [x, y]), x * 2 + y.sum(), rtol=0, atol=0)
    assert (cache.captures, cache.replays, len(cache.keys())) == (2, 5, 2)


def test_cache_evicts_the_least_recently_used():
    cache = eager_cache(capacity=2)
    fn = lambda x: x + 1  # noqa: E731
    for n in (1, 2, 1, 3):  # 2 is the least recently used when 3 arrives
        cache.run(fn, [torch.zeros(n)])
    assert [k.inputs[0][0] for k in cache.keys()] == [(1,), (3,)]
    cache.run(fn, [torch.zeros(2)])
    assert cache.captures == 4


def test_a_capture_that_fails_runs_eagerly_with_one_warning():
    attempts = []

    def refuse(fn, inputs, pool):
        attempts.append(1)
        raise RuntimeError("operation not permitted when stream is capturing\nmore detail")

    cache = GraphCache(capture=refuse, devices=("cpu",), device_time_only=False)
    x = torch.randn(4)
    with pytest.warns(RuntimeWarning, match="capture failed.*operation not permitted when stream is capturing; "):
        torch.testing.assert_close(cache.run(torch.exp, [x]), x.exp())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torch.testing.assert_close(cache.run(torch.exp, [x]), x.exp())  # no second attempt, no second warning
    assert len(attempts) == 1 and cache.captures == 0 and len(cache.failures) == 1
    attempts.clear()
    cache = GraphCache(capture=refuse, devices=("cpu",))  # device time first, then the eager choice, then eager
    with pytest.warns(RuntimeWarning) as caught:
        torch.testing.assert_close(cache.run(torch.exp, [x]), x.exp())
    assert len(attempts) == 2 and cache.captures == 0 and len(cache.failures) == 1
    assert ["by device time failed" in str(w.message) for w in caught] == [True, False]


def test_a_capture_that_fails_only_on_the_device_time_backends_is_captured_with_the_eager_choice():
    """A device-time backend that cannot be captured here (a Triton without what its kernel needs) must
    not cost the graph: the capture is made again with the eager choice, with one warning saying so."""
    from surge_ops import _dispatch

    def capture(fn, inputs, pool):
        if _dispatch._device_time_only:
            raise RuntimeError("the TMA kernel did not compile")
        return capture_eagerly(fn, inputs, pool)

    cache = GraphCache(capture=capture, devices=("cpu",))
    x = torch.randn(4)
    with pytest.warns(RuntimeWarning, match="by device time failed.*did not compile; capturing with the eager choice"):
        torch.testing.assert_close(cache.run(torch.exp, [x]), x.exp())
    assert cache.captures == 1 and not cache.failures and list(cache.eager_choice.values()) == [
        "RuntimeError: the TMA kernel did not compile"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torch.testing.assert_close(cache.run(torch.exp, [x]), x.exp())
    assert cache.replays == 2


def test_a_capture_chooses_backends_by_device_time_and_replays_do_not_change_it():
    """The capture (warm-ups included: a CUDA capture runs ``fn`` there) runs inside
    surge_ops.device_time_only(); the calls around it, and an eager replay, keep the eager choice."""
    from surge_ops import _dispatch

    seen = []

    def fn(x):
        seen.append(_dispatch._device_time_only)
        return x + 1

    def capture_running_fn(fn, inputs, pool):  # as a CUDA capture does: fn runs while capturing
        fn(*inputs)
        return capture_eagerly(fn, inputs, pool)

    for device_time_only in (True, False):
        seen.clear()
        cache = GraphCache(capture=capture_running_fn, devices=("cpu",), device_time_only=device_time_only)
        cache.run(fn, [torch.zeros(3)])
        cache.run(fn, [torch.zeros(3)])
        assert seen == [device_time_only, False, False], seen
        assert copy.deepcopy(cache).device_time_only is device_time_only
    assert _dispatch._device_time_only is False
    with pytest.raises(TypeError, match="device_time_only must be a bool"):
        GraphCache(device_time_only=1)


@pytest.mark.parametrize("capacity", [0, -1, 1.5, None])
def test_cache_capacity_must_be_a_positive_int(capacity):
    with pytest.raises(ValueError, match="capacity must be an int >= 1"):
        GraphCache(capacity=capacity)


def test_default_cache_captures_only_on_cuda():
    cache = GraphCache()
    assert cache.supports("cuda") and cache.supports(torch.device("cuda", 1)) and not cache.supports("cpu")
    with pytest.raises(TypeError, match="graph_cache must be a surge.inference.GraphCache"):
        tiny_model().graph_cache = {}


def test_moving_copying_or_loading_the_model_drops_its_captures():
    model = tiny_model()
    model.graph_cache = eager_cache()
    image = torch.rand(3, 24, 30)
    model.infer(image, num_tokens=16)
    assert captured(model.graph_cache) == {"encoder+decoder": 1, "focal-shift": 1}
    assert copy.deepcopy(model).graph_cache.keys() == []  # a copy's tensors are not the captured ones
    model.load_state_dict(model.state_dict())
    assert model.graph_cache.keys() == []
    model.infer(image, num_tokens=16)
    model.double().float()
    assert model.graph_cache.keys() == []


# ---------------------------------------------------------------------------------- infer on a CPU


def test_cuda_graphs_switch_is_a_no_op_on_the_cpu():
    model = tiny_model()
    image = torch.rand(3, 24, 33)  # its bucket would change the grid at 36 tokens: it must not here
    assert token_grid(36, 33 / 24) != token_grid(36, bucket_aspect_ratio(33 / 24))
    on, off = (model.infer(image, num_tokens=36, cuda_graphs=flag) for flag in (True, False))
    for key in on:
        torch.testing.assert_close(on[key], off[key], rtol=0, atol=0)
    assert model.graph_cache.captures == 0


def test_infer_warns_about_an_ill_posed_map_on_every_call_through_the_captured_solve():
    # The captured solve only flags the map; infer warns on the host, at the capture and at every replay.
    from surge.geometry import IllPosedMapWarning, normalized_view_plane_uv

    model = tiny_model()
    model.graph_cache = eager_cache()
    uv = normalized_view_plane_uv(40, 30, dtype=torch.float32)
    plane = torch.cat([uv * 1.5, torch.full((30, 40, 1), 1.5)], -1)[None]  # fronto-parallel: any shift fits
    for _ in range(2):
        with pytest.warns(IllPosedMapWarning, match="1 of 1 point maps"):
            result = model._camera_geometry(plane.clone(), None, False, 40 / 30, model.graph_cache)
        assert float(result["depth"].amin()) == pytest.approx(1.5)  # the start: no shift
    assert captured(model.graph_cache) == {"focal-shift": 1} and model.graph_cache.replays == 2


def test_mixed_sizes_share_the_captures_of_their_buckets():
    """A folder's worth of sizes: one capture per bucketed grid, every other call replays; where the
    bucket keeps the grid, replaying is the eager result exactly."""
    model = tiny_model()
    # 24 x 33 has a grid of its own (5 x 7) but shares the 4:3 bucket's (5 x 6)
    sizes = [(36, 48), (72, 96), (30, 40), (24, 33), (48, 36), (96, 72), (50, 50), (44, 44), (30, 44)]
    grids = {model.token_grid_for(h, w, 36, cuda_graphs=True) for h, w in sizes}  # default cache: CPU -> exact
    model.graph_cache = eager_cache()
    bucketed = [model.token_grid_for(h, w, 36, cuda_graphs=True) for h, w in sizes]
    assert bucketed == [token_grid(36, bucket_aspect_ratio(w / h)) for h, w in sizes]
    for (h, w), grid in zip(sizes, bucketed):
        image = torch.rand(3, h, w)
        replayed = model.infer(image, num_tokens=36)
        assert replayed["points"].shape == (h, w, 3)
        if grid == token_grid(36, w / h):
            eager = model.infer(image, num_tokens=36, cuda_graphs=False)
            torch.testing.assert_close(replayed["points"], eager["points"], rtol=0, atol=0)
    assert len(set(bucketed)) < len({token_grid(36, w / h) for h, w in sizes})
    assert captured(model.graph_cache) == {"encoder+decoder": len(set(bucketed)), "focal-shift": 1}  # 64 x 64 solve
    assert model.graph_cache.captures == len(set(bucketed)) + 1 and model.graph_cache.replays == 2 * len(sizes)
    assert grids == {token_grid(36, w / h) for h, w in sizes}


def test_batch_size_and_settings_are_captured_separately():
    model = tiny_model()
    model.graph_cache = eager_cache()
    image = torch.rand(2, 3, 24, 30)
    model.infer(image, num_tokens=16)
    model.infer(image[:1], num_tokens=16)
    model.infer(image, num_tokens=16, decoder_precision="bf16")
    model.infer(image, num_tokens=16, autocast_dtype=torch.bfloat16)
    model.infer(image, num_tokens=16, fov_x=60.0)
    model.infer(image, num_tokens=16)
    # encoder + decoder: batch 2, batch 1, bf16 decoder, bf16 encoder; focal / shift: batch 2, 1, known fov
    assert captured(model.graph_cache) == {"encoder+decoder": 4, "focal-shift": 3}
    assert model.graph_cache.replays == 2 * 6


# ----------------------------------------------------------------------------------------- buckets


def test_bucket_is_the_nearest_ratio_in_log_space():
    ladder = [2 ** (k / BUCKETS_PER_OCTAVE) for k in range(-64, 65)]
    rng = random.Random(0)
    for _ in range(500):
        ratio = math.exp(rng.uniform(-2.5, 2.5))
        nearest = min(ladder, key=lambda r: abs(math.log(r / ratio)))
        assert bucket_aspect_ratio(ratio) == pytest.approx(nearest, rel=1e-12)
        assert abs(math.log(bucket_aspect_ratio(ratio) / ratio)) <= math.log(2) / (2 * BUCKETS_PER_OCTAVE) + 1e-12
    assert bucket_aspect_ratio(1.0) == 1.0 and bucket_aspect_ratio(2.0) == 2.0


@pytest.mark.parametrize("ratio", [0.0, -1.0, math.inf, math.nan])
def test_bucket_of_a_degenerate_ratio_is_refused(ratio):
    with pytest.raises(ValueError, match="aspect_ratio must be a positive finite number"):
        bucket_aspect_ratio(ratio)


def test_photo_folders_need_few_grids():
    rng = random.Random(1)
    common = [(3000, 4000), (4032, 3024), (1080, 1920), (1920, 1080), (2000, 3000), (480, 640), (1000, 1000)]
    sizes = common + [(rng.randint(400, 4000), rng.randint(400, 4000)) for _ in range(300)]
    sizes = [(h, w) for h, w in sizes if 0.5 <= w / h <= 2]
    exact = {token_grid(2802, w / h) for h, w in sizes}
    bucketed = {token_grid(2802, bucket_aspect_ratio(w / h)) for h, w in sizes}
    assert len(bucketed) <= 2 * BUCKETS_PER_OCTAVE + 1 < len(exact)
    assert len({token_grid(2802, bucket_aspect_ratio(w / h)) for h, w in common}) == len({w / h for h, w in common})


# -------------------------------------------------------------------------------------------- GPU


def _same(a: dict, b: dict, atol: float = 0.0):
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0 if atol == 0 else 1e-5, atol=atol)


@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp32-strict", "tf32", "bf16"])
def test_graph_replay_gives_the_eager_output(precision):
    torch.manual_seed(0)
    model = tiny_model("cuda")
    height, width = 36, 48  # 4:3 sits on a bucket: the graph and eager run the same grid
    assert model.token_grid_for(height, width, 36, cuda_graphs=True) == token_grid(36, width / height)
    images = [torch.rand(1, 3, height, width, device="cuda") for _ in range(3)]
    with surge_ops.device_time_only():  # the backends a capture chooses (the TMA main loop on Hopper)
        eager = [model.infer(x, num_tokens=36, decoder_precision=precision, cuda_graphs=False) for x in images]
    replayed = [model.infer(x, num_tokens=36, decoder_precision=precision) for x in images]
    for a, b in zip(replayed, eager):
        _same(a, b, atol=1e-5)
    again = model.infer(images[0], num_tokens=36, decoder_precision=precision)  # static buffers refilled
    _same(again, replayed[0])
    assert captured(model.graph_cache) == {"encoder+decoder": 1, "focal-shift": 1}
    assert (model.graph_cache.replays, model.graph_cache.failures) == (2 * 4, {})


@pytest.mark.cuda
def test_mixed_sizes_reuse_captures_on_the_gpu():
    torch.manual_seed(0)
    model = tiny_model("cuda")
    sizes = [(36, 48), (72, 96), (24, 33), (48, 36), (96, 72), (50, 50), (30, 30), (36, 48)]
    for h, w in sizes:
        result = model.infer(torch.rand(3, h, w, device="cuda"), num_tokens=36)
        assert result["points"].shape == (h, w, 3) and bool(torch.isfinite(result["points"]).all())
    buckets = {model.token_grid_for(h, w, 36, cuda_graphs=True) for h, w in sizes}
    assert captured(model.graph_cache) == {"encoder+decoder": len(buckets), "focal-shift": 1} and len(buckets) == 3
    assert model.graph_cache.replays == 2 * len(sizes) and not model.graph_cache.failures
    assert all(seconds > 0 for seconds in model.graph_cache.capture_seconds.values())


@pytest.mark.cuda
def test_activation_bound_is_below_the_measured_peak():
    from surge.inference import checks

    torch.manual_seed(0)
    model = tiny_model("cuda")
    image = torch.rand(1, 3, 90, 120, device="cuda")
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    budget = model.num_tokens_range[1]  # the most infer takes: the largest activations
    model.infer(image, num_tokens=budget, decoder_precision="fp32", cuda_graphs=False)
    peak = torch.cuda.max_memory_allocated() - base
    rows, cols = model.token_grid_for(90, 120, budget)
    assert checks.needed_bytes(model._decoder_limits()[1], rows, cols, 1, 4, 90 * 120) <= peak


def test_a_capture_keeps_no_tensor_of_its_first_call():
    """The captured function must not hold the first image (a 12 MP photo is 150 MB on the card)."""
    import gc
    import weakref

    model = tiny_model()
    model.graph_cache = eager_cache()
    image = torch.rand(3, 30, 40)
    alive = weakref.ref(image)
    model.infer(image, num_tokens=16)
    del image
    gc.collect()
    assert alive() is None
