"""``decoder_precision_quality.py``: the TF32 rounding against a float64 definition, the emulated
layers against their rounded operands, the statistics and the choice of a default, and the script
end to end on a tiny checkpoint."""

from __future__ import annotations

import json
import math

import pytest
import torch
import torch.nn.functional as F

from benchmarks import decoder_precision_quality as script
from surge import SurGe
from surge.models.configs import tiny_config


def tf32_reference(x: float) -> float:
    """x rounded to 11 significant bits (TF32's 10 + the implicit one), halves away from zero."""
    if x == 0 or not math.isfinite(x):
        return x
    mantissa, exponent = math.frexp(x)  # |mantissa| in [0.5, 1)
    scaled = abs(mantissa) * 2**11
    return math.copysign(math.floor(scaled + 0.5) / 2**11, mantissa) * 2.0**exponent


def test_tf32_rounding_matches_the_definition():
    values = torch.cat([torch.randn(2000) * 10 ** torch.randint(-30, 30, (2000,)).float(),
                        torch.tensor([1 + 1 / 2**11, -(1 + 3 / 2**11), 1 + 1 / 2**12, 0.0, -0.0, 65504.0])])
    values = values[(values.abs() > 1e-37) | (values == 0)]  # normal numbers: TF32 keeps fp32's exponent range
    rounded = script.round_to_tf32(values)
    expected = torch.tensor([tf32_reference(v) for v in values.tolist()], dtype=torch.float64)
    assert torch.equal(rounded.double(), expected)
    assert script.round_to_tf32(torch.tensor([1 + 1 / 2**11])).item() == 1 + 2 / 2**11  # a tie goes away from zero


@pytest.mark.parametrize("linears, attention", [(False, False), (True, True)])
def test_emulation_rounds_the_operands_of_the_decoders_layers(linears, attention):
    torch.manual_seed(0)
    model = SurGe.from_config(tiny_config()).eval()
    model.points_head.set_attention(backend="torch")
    with script.emulated_tf32(model, linears=linears, attention=attention) as emulated:
        decoder = emulated.points_head
        conv = decoder.stages[0].upsample.refine
        x = torch.randn(1, conv.in_channels, 7, 5)
        expected = F.conv2d(script.round_to_tf32(x), script.round_to_tf32(model.points_head.stages[0].upsample.refine.weight),
                            conv.bias, padding=conv.padding)
        torch.testing.assert_close(conv(x), expected, rtol=0, atol=0)
        linear = decoder.stages[1].blocks[0].mlp[0]
        h = torch.randn(3, linear.in_features)
        plain = model.points_head.stages[1].blocks[0].mlp[0]
        want = F.linear(script.round_to_tf32(h), script.round_to_tf32(plain.weight), plain.bias) if linears else plain(h)
        torch.testing.assert_close(linear(h), want, rtol=0, atol=0)
        import surge_ops

        q, k, v = (torch.randn(1, 6, 6, 2, 4) for _ in range(3))
        out = surge_ops.na2d(q, k, v, 3, backend="torch")
    exact = surge_ops.na2d(q, k, v, 3, backend="torch")
    rounded_operands = surge_ops.na2d(*(script.round_to_tf32(t) for t in (q, k, v)), 3, backend="torch")
    if attention:  # and P rounded too: not merely the rounded operands
        assert 0 < (out - rounded_operands).abs().max() < 1e-2 and 0 < (out - exact).abs().max() < 1e-2
    else:
        torch.testing.assert_close(out, exact, rtol=0, atol=0)
    assert model.points_head.stages[0].upsample.refine._forward_pre_hooks == {}  # the original is untouched


def rows_of(deltas: dict[str, dict[str, float]], spread: float = 1.0):
    """compare() rows of policies whose per-scene metrics are the reference's plus ``deltas[name][metric]``."""
    reference = [{m: 10.0 + spread * i for m in script.METRICS} for i in range(4)]
    points = [torch.ones(2, 2, 3)] * 4
    return [script.compare(name, [{m: r[m] + delta[m] for m in script.METRICS} for r in reference], reference, points, points)
            for name, delta in deltas.items()]


def costs(glob: float, loc: float, normal: float) -> dict[str, float]:
    return {"abs_rel_glob": glob, "abs_rel_loc": loc, "mae_normal": normal}


def test_a_change_below_the_standard_error_and_the_reported_unit_is_unresolved():
    rows = rows_of({"bf16": costs(5e-5, 5e-5, 0.2), "tf32 (emulated)": costs(5e-5, -5e-5, 0.05), "fp32 (emulated)": costs(0, 0, 0)})
    bf16, tf32, fp32 = rows
    standard_error = math.sqrt(sum((i - 1.5) ** 2 for i in range(4)) / 3) / 2  # 0.645: the units are smaller
    assert bf16["mae_normal_delta"] == pytest.approx(0.2) and bf16["mae_normal_resolution"] == 0.1
    assert bf16["abs_rel_glob_resolution"] == 1e-4 < standard_error
    assert [r["below_resolution"] for r in rows] == [False, True, True]  # bf16 moves MAE_normal by 2 reported units
    order = ["bf16", "tf32", "fp32", "fp32-strict"]
    assert script.default_policy(rows, order) == "tf32"
    assert script.default_policy(rows_of({"bf16": costs(5e-5, 5e-5, 0.05)}), order) == "bf16"
    tight = rows_of({"bf16": costs(0, 0, 0.01)}, spread=1e-3)  # the scenes agree closely: the error decides
    assert tight[0]["mae_normal_resolution"] == pytest.approx(1e-3 * standard_error) and not tight[0]["below_resolution"]
    costly = rows_of({"bf16": costs(1, 1, 1), "tf32 (emulated)": costs(1, 1, 1), "fp32 (emulated)": costs(1, 1, 1)})
    assert script.default_policy(costly, order) == "fp32-strict"
    assert script.default_policy(costly, ["bf16", "fp32"], exact=["fp32"]) == "fp32"  # a CPU: fp32 is exact


@pytest.mark.slow
def test_script_end_to_end_on_a_saved_model(tmp_path):
    torch.manual_seed(0)
    config = tiny_config()
    SurGe.from_config(config).save_pretrained(tmp_path / "model")
    (tmp_path / "model" / script.TRAINING_RECORD).write_text(json.dumps({"trained_steps": 0}))
    result = script.main(["--weights", str(tmp_path / "model"), "--scenes", "3", "--tokens", "16", "--bucket-tokens", "16",
                          "--repeats", "2", "--out", str(tmp_path / "results")])
    names = [r["policy"] for r in result["rows"]]
    assert names == ["fp32-strict", "bf16", "tf32 (emulated)", "fp32 (emulated)", "fp32-strict (unfused)"]
    assert set(result["defaults"]) == {"cuda", "cpu"} and result["defaults"]["cuda"] in script.H100_DECODER_MS
    saved = json.loads(next((tmp_path / "results").glob("decoder_precision_quality_cpu_*.json")).read_text())
    assert saved["model"]["trained_steps"] == 0 and len(saved["per_scene"]["bf16"]) == 3


def test_arguments_are_checked(capsys):
    for argv, message in ((["--scenes", "1"], "--scenes must be >= 2"), (["--train-seconds", "0"], "--train-seconds must be > 0")):
        with pytest.raises(SystemExit):
            script.main(argv)
        assert message in capsys.readouterr().err
