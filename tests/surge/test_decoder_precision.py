"""The decoder's precision policies in ``SurGe.infer``: names, defaults, what each scope switches, and
that infer runs its decoder under the chosen one (and its encoder and geometry as before)."""

from __future__ import annotations

import pytest
import torch

from surge import SurGe
from surge.inference import DECODER_PRECISIONS, DEFAULT_DECODER_PRECISION, decoder_precision
from surge.models.configs import tiny_config

from .test_infer_inputs import model  # noqa: F401 -- the tiny model fixture


def test_policy_names_are_design_section_6s():
    assert list(DECODER_PRECISIONS) == ["fp32-strict", "fp32", "tf32", "bf16"]
    flags = {name: (p.matmul_tf32, p.cudnn_tf32, p.autocast) for name, p in DECODER_PRECISIONS.items()}
    assert flags == {"fp32-strict": (False, False, None), "fp32": (False, True, None), "tf32": (True, True, None),
                     "bf16": (False, True, torch.bfloat16)}


def test_default_is_per_device():
    assert decoder_precision(None, torch.device("cpu")).name == DEFAULT_DECODER_PRECISION["cpu"]
    assert decoder_precision(None, "cuda:0").name == DEFAULT_DECODER_PRECISION["cuda"]
    assert decoder_precision(None, "meta").name == "fp32"
    assert decoder_precision("tf32", "cpu").name == "tf32"


@pytest.mark.parametrize("name", ["fp16", "BF16", "", 16, torch.bfloat16])
def test_unknown_policy_is_refused(name):
    with pytest.raises(ValueError, match=r"decoder_precision must be one of .*got"):
        decoder_precision(name, "cpu")


@pytest.mark.parametrize("name", list(DECODER_PRECISIONS))
def test_scope_sets_autocast_and_leaves_cpu_flags_alone(name):
    policy = DECODER_PRECISIONS[name]
    flags = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    with torch.autocast("cpu", dtype=torch.bfloat16):  # the caller's autocast does not leak in
        with policy.scope(torch.device("cpu")):
            assert torch.is_autocast_enabled("cpu") == (policy.autocast is not None)
            assert not torch.is_autocast_cache_enabled()
            assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == flags
            product = torch.randn(4, 8) @ torch.randn(8, 4)
        assert torch.is_autocast_enabled("cpu")
    assert product.dtype == (policy.autocast or torch.float32)


def test_fp32_policies_agree_on_the_cpu_and_bf16_is_the_autocast_decoder(model):
    image = torch.rand(2, 3, 30, 36)
    results = {name: model.infer(image, num_tokens=16, decoder_precision=name) for name in DECODER_PRECISIONS}
    for name in ("fp32", "tf32"):  # no TF32 on a CPU
        torch.testing.assert_close(results[name]["points"], results["fp32-strict"]["points"], rtol=0, atol=0)
    # bf16: the decoder under bf16 autocast, computed here step by step through the model's pieces
    features = model.decoder_features(image, 16)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        raw = model.points_head.forward_channels_last(features)[-1]
    points = model._output_points(raw.float(), (30, 36))
    expected = model._camera_geometry(points, None, True, 36 / 30)
    torch.testing.assert_close(results["bf16"]["points"], expected["points"], rtol=1e-6, atol=1e-6)
    difference = (results["bf16"]["points"] - results["fp32"]["points"]).norm() / results["fp32"]["points"].norm()
    assert 0 < difference < 0.1


def test_default_precision_on_the_cpu_is_the_forward_pass(model):
    """fp32 (the CPU default) runs the decoder as ``forward`` does, whatever the caller's autocast."""
    image = torch.rand(1, 3, 28, 28)
    with torch.no_grad():
        raw = model(image, 16)["points"]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        result = model.infer(image, num_tokens=16, force_projection=False)
    shift = result["points"][..., 2] - raw[..., 2]
    torch.testing.assert_close(result["points"][..., :2], raw[..., :2], rtol=0, atol=0)
    torch.testing.assert_close(shift, shift.flatten()[0].expand_as(shift), rtol=0, atol=1e-5)


@pytest.mark.cuda
@pytest.mark.parametrize("name", list(DECODER_PRECISIONS))
def test_scope_sets_and_restores_the_tf32_flags_on_cuda(name):
    policy = DECODER_PRECISIONS[name]
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    with policy.scope(torch.device("cuda")):
        assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == (policy.matmul_tf32, policy.cudnn_tf32)
        assert torch.is_autocast_enabled("cuda") == (policy.autocast is not None)
    assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == before


@pytest.mark.cuda
def test_policies_on_the_gpu_order_by_their_rounding():
    torch.manual_seed(0)
    model = SurGe.from_config(tiny_config(width=64)).eval().cuda()
    image = torch.rand(1, 3, 48, 64, device="cuda")
    points = {name: model.infer(image, num_tokens=36, decoder_precision=name, cuda_graphs=False)["points"]
              for name in DECODER_PRECISIONS}
    error = {name: float((p - points["fp32-strict"]).norm() / points["fp32-strict"].norm()) for name, p in points.items()}
    assert error["fp32-strict"] == 0 and error["tf32"] < 1e-2 and error["bf16"] < 1e-1
    assert error["tf32"] <= error["bf16"]
