"""What ``SurGe.infer`` accepts, argument by argument and class by class (type, shape, dtype, range,
layout): everything else is refused with an error naming the argument, the value and what is allowed."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from surge import SurGe
from surge.inference import checks
from surge.models.configs import surge_config, tiny_config
from surge.models.encoder import token_grid


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    model = SurGe.from_config(tiny_config()).eval()
    model.points_head.set_attention(backend="torch")
    return model


def image(*shape, dtype=torch.float32):
    return torch.rand(*shape).to(dtype)


# ------------------------------------------------------------------------------------------ image


@pytest.mark.parametrize("value, kind", [
    (np.random.rand(3, 20, 24).astype(np.float32), "numpy"),
    ([[[0.5]]], "list"),
    (None, "NoneType"),
])
def test_image_of_another_type_is_refused_by_name(model, value, kind):
    with pytest.raises(TypeError, match=rf"image must be a torch\.Tensor.*{kind}") as error:
        model.infer(value, num_tokens=16)
    if kind == "numpy":
        assert "torch.from_numpy" in str(error.value)


@pytest.mark.parametrize("shape", [(1, 4, 20, 24), (1, 1, 20, 24), (20, 24), (1, 1, 3, 20, 24), (20, 24, 3)])
def test_image_of_another_shape_is_refused(model, shape):
    with pytest.raises(ValueError, match=r"image must be RGB \[B, 3, H, W\] or \[3, H, W\], got shape " + re_shape(shape)):
        model.infer(torch.rand(shape), num_tokens=16)


def re_shape(shape) -> str:
    return r"\(" + r", ".join(map(str, shape)) + (r",\)" if len(shape) == 1 else r"\)")


def test_empty_batch_is_refused(model):
    with pytest.raises(ValueError, match=r"empty batch \(shape \(0, 3, 20, 24\)\)"):
        model.infer(torch.rand(0, 3, 20, 24), num_tokens=16)


@pytest.mark.parametrize("height, width", [(0, 24), (20, 0), (1, 1), (1, 4000), (4000, 1)])
def test_image_too_small_to_decode_is_refused(model, height, width):
    with pytest.raises(ValueError, match=rf"image is {height} x {width} pixels .*each side must be >= 2"):
        model.infer(torch.rand(1, 3, height, width), num_tokens=16)


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.int16, torch.bool, torch.complex64])
def test_image_of_another_dtype_is_refused(model, dtype):
    with pytest.raises(TypeError, match=rf"image must be uint8 \(0\.\.255\) or floating point \(0\.\.1\), got dtype {dtype}"):
        model.infer(torch.zeros(3, 20, 24, dtype=dtype), num_tokens=16)


def test_uint8_image_is_scaled_to_unit_range(model):
    pixels = torch.randint(0, 256, (3, 26, 30), dtype=torch.uint8)
    from_uint8 = model.infer(pixels, num_tokens=16)
    from_float = model.infer(pixels.double() / 255, num_tokens=16)
    for key in from_uint8:
        torch.testing.assert_close(from_uint8[key], from_float[key], rtol=0, atol=0)
    # the silent case: 0..255 must not act as a float image scaled by 255
    with pytest.raises(ValueError, match="image values must be in"):
        model.infer(pixels.float(), num_tokens=16)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
def test_other_float_dtypes_in_range_are_accepted(model, dtype):
    values = torch.rand(3, 26, 30).to(dtype)
    result = model.infer(values, num_tokens=16)
    expected = model.infer(values.float(), num_tokens=16)
    torch.testing.assert_close(result["points"], expected["points"], rtol=0, atol=0)


@pytest.mark.parametrize("low, high, note", [
    (-100.0, 155.0, ""), (-1e-3, 0.5, ""), (0.0, 1.0 + 1e-6, ""), (0.0, math.inf, "non-finite"), (0.0, math.nan, "non-finite"),
])
def test_float_image_outside_unit_range_is_refused(model, low, high, note):
    values = torch.rand(1, 3, 20, 24) * 0.5 + 0.25
    values[0, 1, 3, 4], values[0, 2, 5, 6] = low, high
    with pytest.raises(ValueError, match=r"image values must be in \[0, 1\] .*got min") as error:
        model.infer(values, num_tokens=16)
    assert note in str(error.value)


def test_layouts_give_the_same_result(model):
    values = torch.rand(1, 3, 24, 28)
    reference = model.infer(values, num_tokens=16)["points"]
    transposed = values.transpose(2, 3).contiguous().transpose(2, 3)  # same values, other strides
    channels_last = values.contiguous(memory_format=torch.channels_last)
    for variant in (transposed, channels_last, values[0]):
        points = model.infer(variant, num_tokens=16)["points"]
        torch.testing.assert_close(points.reshape(reference.shape), reference, rtol=0, atol=0)
    batched = model.infer(values.expand(3, -1, -1, -1), num_tokens=16)["points"]  # stride-0 batch
    for i in range(3):
        torch.testing.assert_close(batched[i], reference[0], rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------------------------------- num_tokens


@pytest.mark.parametrize("value, error", [(16.0, TypeError), (True, TypeError), (None, TypeError), ("most", ValueError),
                                          ("16", ValueError), (0, ValueError), (-3, ValueError)])
def test_num_tokens_of_another_type_or_below_one_is_refused(model, value, error):
    with pytest.raises(error, match=r"num_tokens must be"):
        model.infer(torch.rand(3, 20, 24), num_tokens=value)


def test_numpy_integer_num_tokens_is_accepted(model):
    values = torch.rand(3, 20, 24)
    torch.testing.assert_close(model.infer(values, num_tokens=np.int64(16))["points"],
                               model.infer(values, num_tokens=16)["points"], rtol=0, atol=0)


@pytest.mark.parametrize("height, width", [(20, 24), (30, 20), (18, 60), (64, 20)])
def test_budget_below_the_decoders_window_names_the_smallest_that_runs(model, height, width):
    values = torch.rand(3, height, width)
    with pytest.raises(ValueError, match=r"num_tokens=1 gives a [01] x [01] token grid .* needs at least 3 x 3: "
                                         r"num_tokens must be in (\d+)\.\.(\d+)") as error:
        model.infer(values, num_tokens=1)
    smallest = int(re.search(r"must be in (\d+)\.\.", str(error.value)).group(1))
    # independent: the first budget whose released-rule grid is >= 3 x 3
    expected = next(n for n in range(1, 10_000) if min(token_grid(n, width / height)) >= 3)
    assert smallest == expected
    assert model.infer(values, num_tokens=smallest)["points"].shape == (height, width, 3)
    with pytest.raises(ValueError, match="needs at least 3 x 3"):
        model.infer(values, num_tokens=smallest - 1)


def needed(model, n, height, width, element_size=4):
    """The memory lower bound of budget ``n`` on an H x W image, from the model's own layer widths."""
    return checks.needed_bytes(model._decoder_limits()[1], *token_grid(n, width / height), 1, element_size, height * width)


def test_a_budget_too_large_for_memory_names_the_allowed_range(model, monkeypatch):
    height, width = (int(v) for v in torch.randint(20, 40, (2,)))
    high = model.num_tokens_range[1]
    smallest = checks.smallest_budget((3, 3), width / height)
    # A device whose memory ends between two random consecutive costs of the budgets that run.
    costs = sorted({needed(model, n, height, width) for n in range(smallest, high + 1)})
    pick = int(torch.randint(0, len(costs) - 1, ()))
    memory = (costs[pick] + costs[pick + 1]) // 2
    monkeypatch.setattr(checks, "memory_bytes", lambda device: memory)
    fitting = [n for n in range(smallest, high + 1) if needed(model, n, height, width) <= memory]
    with pytest.raises(ValueError, match=rf"num_tokens={high} needs more memory than this device has .*"
                                         rf"num_tokens must be in {smallest}\.\.(\d+) for this image") as error:
        model.infer(torch.rand(3, height, width), num_tokens="max")
    assert int(re.search(r"must be in \d+\.\.(\d+)", str(error.value)).group(1)) == max(fitting) < high
    assert model.infer(torch.rand(3, height, width), num_tokens=max(fitting))["points"].shape == (height, width, 3)


@pytest.mark.parametrize("budget", [37, 10**6, 2**40])
def test_a_budget_above_the_models_range_is_refused_with_its_cost(model, budget):
    """A budget above num_tokens_range once passed the memory bound and ended in the allocator
    (10**6 on a 20 x 24 image: "DefaultCPUAllocator: can't allocate 2046697472 bytes")."""
    height, width = (int(v) for v in torch.randint(20, 40, (2,)))
    low, high = model.num_tokens_range
    with pytest.raises(ValueError, match=rf"num_tokens={budget} is above the model's num_tokens_range {low}\.\.{high}: "
                                         rf"num_tokens must be <= {high} \('max'\)\. For a {height} x {width} image it "
                                         r"would take at least ([\d.,]+) (\w+) of activations, against ([\d.,]+) (\w+) at "
                                         rf"{high}$") as error:
        model.infer(torch.rand(3, height, width), num_tokens=budget)
    cost, cost_unit, at_high, high_unit = re.search(r"at least ([\d.,]+) (\w+) .* against ([\d.,]+) (\w+)", str(error.value)).groups()
    units = {"bytes": 1, "KiB": 2**10, "MiB": 2**20, "GiB": 2**30, "TiB": 2**40, "PiB": 2**50}
    for shown, unit, n in ((cost, cost_unit, budget), (at_high, high_unit, high)):
        assert float(shown.replace(",", "")) * units[unit] == pytest.approx(needed(model, n, height, width), rel=6e-3)
    with pytest.raises(ValueError, match=rf"num_tokens={budget} is above"):
        model.token_grid_for(height, width, budget)
    assert model.infer(torch.rand(3, height, width), num_tokens=high)["points"].shape == (height, width, 3)


def test_an_image_whose_window_needs_more_than_the_range_names_both(model):
    height, width = 20, 20 * int(torch.randint(5, 12, ()))  # aspect ratio 5..11: the 3 x 3 window takes > 36 tokens
    smallest = checks.smallest_budget((3, 3), width / height)
    assert smallest > model.num_tokens_range[1]
    with pytest.raises(ValueError, match=rf"the decoder needs at least 3 x 3, which takes num_tokens >= {smallest}, above "
                                         r"the model's num_tokens_range 16\.\.36: the image is too elongated"):
        model.infer(torch.rand(3, height, width), num_tokens="max")


@pytest.mark.slow  # builds the released model's modules (on the meta device)
def test_released_model_on_an_80_gib_card_refuses_a_million_tokens(monkeypatch):
    monkeypatch.setattr(checks, "memory_bytes", lambda device: 80 * 2**30)
    with torch.device("meta"):
        released = SurGe.from_config(surge_config())
    assert released.token_grid_for(480, 640, 2802, decoder_precision="fp32") == token_grid(2802, 640 / 480)
    with pytest.raises(ValueError, match=r"num_tokens=1000000 is above the model's num_tokens_range 1024\.\.2802: .*"
                                         r"at least ([\d.]+) GiB of activations") as error:
        released.token_grid_for(480, 640, 10**6, decoder_precision="fp32")
    assert float(re.search(r"at least ([\d.]+) GiB", str(error.value)).group(1)) > 80
    # Within the range, a card too small for the budget still names what fits.
    monkeypatch.setattr(checks, "memory_bytes", lambda device: 2**29)
    with pytest.raises(ValueError, match=r"num_tokens=2802 needs more memory .*num_tokens must be in 108\.\.(\d+)") as error:
        released.token_grid_for(480, 640, 2802, decoder_precision="fp32")
    assert 108 <= int(re.search(r"must be in \d+\.\.(\d+)", str(error.value)).group(1)) < 2802


def test_smallest_grid_follows_every_stages_window():
    """Stage l runs on the grid times 2^l: a 9-wide window at stage 2 needs a grid of ceil(9 / 2) = 5;
    the decoder itself fails one below."""
    config = tiny_config()
    config["points_head"]["kernel_size"] = [3, 9, 3, 3, 3]
    decoder = SurGe.from_config(config).points_head.set_attention(backend="torch")
    assert checks.minimum_token_grid(decoder) == (5, 5)
    assert checks.minimum_token_grid(SurGe.from_config(tiny_config("ConvStackL")).points_head) == (1, 1)
    assert checks.minimum_token_grid(SurGe.from_config(tiny_config()).points_head) == (3, 3)

    def run(grid):
        features = [torch.randn(1, grid * 2**l, grid * 2**l, d) for l, d in enumerate([18, 2, 2, 2, 2])]
        with torch.no_grad():
            return decoder.forward_channels_last(features)[-1]

    assert run(5).shape == (1, 80, 80, 3)
    with pytest.raises(ValueError, match="kernel_size"):
        run(4)


@pytest.mark.parametrize("aspect_ratio", [0.13, 0.5, 0.77, 1.0, 1.33, 2.9, 11.0])
@pytest.mark.parametrize("min_grid", [(1, 1), (3, 3), (9, 9), (5, 2)])
def test_smallest_budget_is_the_first_that_holds_the_grid(aspect_ratio, min_grid):
    smallest = checks.smallest_budget(min_grid, aspect_ratio)
    holds = lambda n: all(g >= m for g, m in zip(token_grid(n, aspect_ratio), min_grid))  # noqa: E731
    assert holds(smallest) and not any(holds(n) for n in range(1, smallest))


def test_largest_budget_search_finds_the_boundary():
    for boundary in (0, 1, 2, 3, 17, 1000, 123_457):
        assert checks.largest_budget(lambda n: n <= boundary) == boundary


# ------------------------------------------------------------------------------------------ fov_x


@pytest.mark.parametrize("value", [0, 0.0, -60, 180, 180.0, 400, math.nan, math.inf, -math.inf])
def test_fov_outside_zero_to_180_is_refused(model, value):
    with pytest.raises(ValueError, match=r"fov_x must be in \(0, 180\) degrees, got"):
        model.infer(torch.rand(3, 20, 24), num_tokens=16, fov_x=value)


@pytest.mark.parametrize("value", ["60", True, [60.0], object()])
def test_fov_of_another_type_is_refused(model, value):
    with pytest.raises(TypeError, match="fov_x must be a number of degrees"):
        model.infer(torch.rand(3, 20, 24), num_tokens=16, fov_x=value)


def test_fov_per_image_and_its_count(model):
    values = torch.rand(2, 3, 20, 24)
    result = model.infer(values, num_tokens=16, fov_x=torch.tensor([40.0, 75.0]))
    fov = [math.degrees(2 * math.atan(0.5 / fx)) for fx in result["intrinsics"][:, 0, 0].tolist()]
    assert fov == pytest.approx([40.0, 75.0], rel=1e-5)
    one = model.infer(values, num_tokens=16, fov_x=np.float64(50.0))["intrinsics"]
    assert one[:, 0, 0].tolist() == pytest.approx([0.5 / math.tan(math.radians(25))] * 2, rel=1e-6)
    for bad in (torch.tensor([40.0, 50.0, 60.0]), torch.full((2, 1), 50.0)):
        with pytest.raises(ValueError, match=r"fov_x must be one value or one per image \(2\)"):
            model.infer(values, num_tokens=16, fov_x=bad)
    with pytest.raises(ValueError, match=r"fov_x must be in \(0, 180\) degrees, got 190"):
        model.infer(values, num_tokens=16, fov_x=torch.tensor([40.0, 190.0]))


# ------------------------------------------------------------------------------ flags and dtypes


@pytest.mark.parametrize("name", ["resize_output", "force_projection", "cuda_graphs"])
@pytest.mark.parametrize("value", ["no", 1, None, 0.0])
def test_flags_must_be_bools(model, name, value):
    with pytest.raises(TypeError, match=rf"{name} must be True or False, got {value!r}"):
        model.infer(torch.rand(3, 20, 24), num_tokens=16, **{name: value})


@pytest.mark.parametrize("value", [torch.float32, torch.float64, "bf16", torch.int8])
def test_autocast_dtype_outside_the_choices_is_refused(model, value):
    with pytest.raises(ValueError, match=r"autocast_dtype must be None \(fp32\) or one of"):
        model.infer(torch.rand(3, 20, 24), num_tokens=16, autocast_dtype=value)


@pytest.mark.parametrize("value", ["fp16", "FP32", "tf32 ", 32, torch.bfloat16])
def test_decoder_precision_outside_the_policies_is_refused(model, value):
    with pytest.raises(ValueError, match=r"decoder_precision must be one of \['fp32-strict', 'fp32', 'tf32', 'bf16'\]"):
        model.infer(torch.rand(3, 20, 24), num_tokens=16, decoder_precision=value)


def test_image_on_the_meta_device_is_refused(model):
    with pytest.raises(ValueError, match="meta device"):
        model.infer(torch.rand(3, 20, 24, device="meta"), num_tokens=16)


@pytest.mark.parametrize("dtype", [None, torch.bfloat16, torch.float16])
def test_every_autocast_dtype_runs(model, dtype):
    result = model.infer(torch.rand(3, 20, 24), num_tokens=16, autocast_dtype=dtype)
    assert result["points"].dtype == torch.float32 and bool(result["mask"].all())


def test_without_resizing_the_output_stays_at_the_decoders_grid(model):
    rows, cols = model.token_grid_for(20, 24, 16)
    result = model.infer(torch.rand(2, 3, 20, 24), num_tokens=16, resize_output=False)
    assert result["points"].shape == (2, 16 * rows, 16 * cols, 3) and result["intrinsics"].shape == (2, 3, 3)
    assert result["depth"].shape == result["mask"].shape == (2, 16 * rows, 16 * cols)
