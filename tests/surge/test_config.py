"""Training config from YAML (every key checked) and the learning-rate schedule."""

import math

import pytest
import torch
import yaml

from surge.train.config import ConfigError, ScheduleConfig, config_from_dict, load_config
from surge.train.schedule import LRSchedule, parameter_groups

MODEL = {"encoder": {"type": "DINOv2Encoder", "backbone": {"embed_dim": 24, "depth": 1, "num_heads": 2},
                     "intermediate_layers": 1, "dim_out": 16},
         "points_head": {"type": "NAD", "dim_in": [18, 2, 2, 2, 2], "dim_out": [None, None, None, None, 3],
                         "embed_dim": [16, 8, 8, 8, 8], "depth": 1, "head_dim": 8, "kernel_size": 3}}


def test_yaml_round_trip_and_defaults(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"steps": 100, "model": MODEL, "optim": {"decoder_lr": 1e-3},
                                    "data": {"sources": [{"name": "a", "weight": 2}, {"name": "b", "kind": "moge", "path": "x"}]}}))
    config = load_config(path)
    assert config.steps == 100 and config.optim.decoder_lr == 1e-3 and config.optim.backbone_lr == 3e-5
    assert config.data.sources[0].weight == 2.0 and isinstance(config.data.sources[0].weight, float)
    assert config.data.sources[1].kind == "moge" and config.schedule.timescale == 2400


@pytest.mark.parametrize(
    "values,message",
    [
        ({"stpes": 10}, "unknown config key 'stpes'"),
        ({"optim": {"lr": 1.0}}, "unknown config key 'optim.lr'"),
        ({"data": {"sources": [{"wieght": 1}]}}, r"unknown config key 'data.sources\[0\].wieght'"),
        ({"steps": "many"}, "steps must be an int, got .many."),
        ({"optim": {"betas": [0.9]}}, r"optim.betas must have 2 entries, got \[0.9\]"),
        ({"data": {"sources": [{"kind": "moge"}]}}, r"data.sources\[0\].path is required"),
        ({"data": {"sources": [{"kind": "video"}]}}, r"data.sources\[0\].kind must be"),
        ({"device": "tpu"}, "device must be one of 'auto', 'cpu', 'cuda', got 'tpu'"),
        ({}, "model is required"),
    ],
)
def test_bad_configs_name_the_key(values, message):
    values = {"model": MODEL, **values} if values else values
    with pytest.raises(ConfigError, match=message):
        config_from_dict(values)


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("steps: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        load_config(bad)
    typo = tmp_path / "typo.yaml"
    typo.write_text(yaml.safe_dump({"model": MODEL, "loss": {"weights": {}}}))
    with pytest.raises(ConfigError, match="typo.yaml: unknown config key 'loss.weights'"):
        load_config(typo)


def test_schedule_shape():
    s = LRSchedule(ScheduleConfig(), total_steps=120_000)
    assert s.decoder(0) == pytest.approx(1 / 1000) and s.decoder(999) == pytest.approx(1.0)
    assert s.decoder(1000) == pytest.approx(1.0)
    assert s.decoder(1000 + 2400) == pytest.approx(1 / math.sqrt(2))  # rsqrt with timescale 2400
    assert s.decoder(1000 + 3 * 2400) == pytest.approx(0.5)
    start = 108_000  # the last 10 %
    before = 1 / math.sqrt(1 + (start - 1000) / 2400)
    assert s.decoder(start - 1) == pytest.approx(1 / math.sqrt(1 + (start - 1 - 1000) / 2400))
    p = 6000 / 12000
    assert s.decoder(start + 5999) == pytest.approx(before * (1 - math.sqrt(p)) + 0.01)
    assert s.decoder(119_999) == pytest.approx(0.01)  # ends at lr_min
    # Backbone: frozen, then warmed up to the decoder's multiplier at step 2000, then phase-aligned.
    assert s.backbone_frozen(999) and not s.backbone_frozen(1000)
    assert s.backbone(999) == 0 and s.backbone(1000) == pytest.approx(s.decoder(2000) / 1000)
    assert s.backbone(1999) == pytest.approx(s.decoder(2000))
    assert s.backbone(5000) == s.decoder(5000)
    values = [s.decoder(i) for i in range(1000, 120_000, 997)]
    assert all(a >= b for a, b in zip(values, values[1:]))  # never rises after warmup


def test_parameter_groups_and_rates():
    from surge.models.surge import SurGe

    model = SurGe.from_config(MODEL)
    config = config_from_dict({"model": MODEL})
    groups = parameter_groups(model, config.optim)
    names = {id(p): n for n, p in model.named_parameters()}
    backbone = {names[id(p)] for p in groups[1]["params"]}
    assert groups[0]["name"] == "decoder" and groups[1]["name"] == "backbone"
    assert backbone and all(n.startswith("encoder.backbone.") for n in backbone)
    assert any(n.startswith("encoder.output_projections") for n in (names[id(p)] for p in groups[0]["params"]))
    optimizer = torch.optim.AdamW(groups)
    schedule = LRSchedule(config.schedule, 120_000)
    rates = schedule.apply(optimizer, 1500)
    assert rates["decoder"] == pytest.approx(3e-4 / math.sqrt(1 + 500 / 2400))
    assert rates["backbone"] == pytest.approx(3e-5 * 501 / 1000 / math.sqrt(1 + 1000 / 2400))
