"""ConvStack (MoGe-2's points branch): neck then head, checked against a float64 re-implementation of
the definition written with functional ops on the module's own weights."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from surge.models.moge_convstack import ConvStack
from tests.surge.threads import one_thread  # noqa: F401  (autouse)

KWARGS = dict(dim_in=[10, 2, 2, 2], dim_out=[None, None, 4, 3], embed_dim=[12, 8, 6, 4], depth=[0, 2, 1, 0],
              head_depth=[1, 0, 1, 0], upsample_mode=["conv_transpose", "bilinear", "conv_transpose"])


def features(batch, rows, cols, dims=(10, 2, 2, 2)):
    return [torch.randn(batch, rows * 2**l, cols * 2**l, d, dtype=torch.float64) for l, d in enumerate(dims)]


def _conv(x, conv, padding_mode="replicate"):
    pad = conv.padding[0]
    if pad:
        x = F.pad(x, (pad,) * 4, mode="replicate" if padding_mode == "replicate" else "constant")
    return F.conv2d(x, conv.weight, conv.bias)


def _linear(x, layer):  # a 1x1 conv on an NCHW map
    if isinstance(layer, torch.nn.Identity):
        return x
    return torch.einsum("bchw,oc->bohw", x, layer.weight) + layer.bias[:, None, None]


def _reference_pass(stack, maps):
    """MoGe's ConvStack.forward: input 1x1 added to the running map, residual blocks, output 1x1,
    resampler (conv-transpose 2x2 or bilinear, then a replicate-padded 3x3)."""
    outputs, x = [], None
    for level, feature in enumerate(maps):
        feature = _linear(feature, stack.input_projections[level])
        x = feature if x is None else x + feature
        for block in stack.blocks[level]:
            x = x + _conv(F.relu(_conv(F.relu(x), block.conv1)), block.conv2)
        outputs.append(_linear(x, stack.output_projections[level]))
        if level < len(stack.resamplers):
            up = stack.resamplers[level]
            if isinstance(up.resample, torch.nn.ConvTranspose2d):
                x = F.conv_transpose2d(x, up.resample.weight, up.resample.bias, stride=2)
            else:
                x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            x = _conv(x, up.refine)
    return outputs


@pytest.mark.parametrize("rows, cols", [(3, 5), (4, 4)])
def test_matches_the_definition_neck_then_head(rows, cols):
    model = ConvStack(**KWARGS).double()
    inputs = features(2, rows, cols)
    got = model.forward_channels_last(inputs)
    nchw = [f.permute(0, 3, 1, 2) for f in inputs]
    expected = _reference_pass(model.head, _reference_pass(model.neck, nchw))
    assert got[0] is None and got[1] is None
    for level in (2, 3):
        torch.testing.assert_close(got[level].permute(0, 3, 1, 2), expected[level])
    assert got[3].shape == (2, rows * 8, cols * 8, 3)


def test_default_is_moge2_structure():
    model = ConvStack(dim_in=[1026, 2, 2, 2, 2], dim_out=[None] * 4 + [3])
    assert [len(b) for b in model.neck.blocks] == [0, 2, 2, 2, 0]
    assert [len(b) for b in model.head.blocks] == [0, 1, 1, 1, 0]
    assert [p.out_features for p in model.neck.input_projections] == [1024, 256, 128, 64, 32]
    assert [type(r.resample).__name__ for r in model.neck.resamplers] == ["ConvTranspose2d"] * 3 + ["Upsample"]
    assert all(b.conv1.padding_mode == "replicate" for blocks in model.neck.blocks for b in blocks)


def test_grad_checkpointing_changes_no_number():
    model = ConvStack(**KWARGS).double()
    inputs = features(1, 3, 4)
    plain = torch.cat([o.flatten() for o in model.forward_channels_last(inputs) if o is not None])
    plain.square().sum().backward()
    grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    model.set_grad_checkpointing(True)
    again = torch.cat([o.flatten() for o in model.forward_channels_last(inputs) if o is not None])
    again.square().sum().backward()
    assert torch.equal(plain, again)
    assert all(torch.equal(g, p.grad) for g, p in zip(grads, model.parameters()))


def test_wrong_number_of_inputs_names_the_count():
    with pytest.raises(ValueError, match="4 stages but got 3"):
        ConvStack(**KWARGS).forward_channels_last(features(1, 3, 3)[:3])
