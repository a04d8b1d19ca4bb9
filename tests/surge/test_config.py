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
    with pytest.raises(ConfigError, match=r"bad.yaml: not valid YAML: expected ',' or '\]', but got .* at line 2, column 1") as error:
        load_config(bad)
    assert "\n" not in str(error.value)  # one line on the command line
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


# ---- every key, by class ---------------------------------------------------------------------------

SOURCE = {"name": "s", "num_scenes": 4}

# (class, values merged over {"model": MODEL}, message): the message names the dotted key and the value.
KEY_CASES = [
    ("type", {"seed": 1.5}, "seed must be an int, got 1.5"),
    ("type", {"batch_size": "8"}, "batch_size must be an int, got '8'"),
    ("type", {"grad_checkpointing": "yes"}, r"grad_checkpointing must be a bool \(true or false\), got 'yes'"),
    ("type", {"fused_block_max_width": 2.5}, "fused_block_max_width must be an int, got 2.5"),
    ("type", {"output_dir": 3}, "output_dir must be a string, got 3"),
    ("type", {"model": [1]}, r"model must be a mapping, got list \[1\]"),
    ("type", {"data": []}, r"data must be a mapping, got list \[\]"),
    ("type", {"data": {"sources": {"name": "a"}}}, "data.sources must be a list"),
    ("type", {"data": {"sources": [{"cooldown": "no"}]}}, r"data.sources\[0\].cooldown must be a bool"),
    ("type", {"data": {"high_res_area": "big"}}, "data.high_res_area must be a list, got 'big'"),
    ("type", {"optim": {"decoder_lr": "fast"}}, "optim.decoder_lr must be a number, got 'fast'"),
    ("type", {"loss": {"terms": {"loc4": "loc"}}}, "loss.terms.loc4 must be a mapping"),
    ("type", {"loss": {"terms": {"loc4": {"kind": "loc", "level": "4"}}}}, "loss.terms.loc4.level must be an int, got '4'"),
    ("type", {"eval": {"height": 32.0, "width": 32}}, "eval.height must be an int, got 32.0"),
    ("type", {"model": {**MODEL, "points_head": {**MODEL["points_head"], "depth": "three"}}}, "model.points_head.depth must be an int, got 'three'"),
    ("type", {"model": {**MODEL, "encoder": "DINOv2Encoder"}}, "model.encoder must be a mapping, got str 'DINOv2Encoder'"),
    ("key", {"loss": {"terms": {"loc4": {"kind": "loc", "patches": 4}}}}, r"unknown config key 'loss.terms.loc4.patches'; known keys here: align_resolution"),
    ("key", {"loss": {"terms": {"loc4": {"level": 4}}}}, r"loss.terms.loc4.kind is required"),
    ("key", {"loss": {"label_weights": {"synthetic": {"loc8": 1.0}}}}, r"loss.label_weights.synthetic.loc8 names no loss term"),
    ("key", {"model": {**MODEL, "decoder": "NAD"}}, "model.decoder is not an argument of SurGe"),
    ("key", {"model": {**MODEL, "points_head": {**MODEL["points_head"], "layers": 2}}}, "model.points_head.layers is not an argument of NAD"),
    ("choice", {"backbone_precision": "fp16"}, "backbone_precision must be one of 'auto', 'bf16', 'fp32', got 'fp16'"),
    ("choice", {"loss": {"terms": {"x": {"kind": "laplace"}}}}, "loss.terms.x.kind must be one of 'glob', 'loc'"),
    ("choice", {"data": {"sources": [{"label_type": "stereo"}]}}, r"data.sources\[0\].label_type must be a label type of loss.label_weights \(synthetic, sfm, lidar\), got 'stereo'"),
    ("range", {"steps": 0}, "steps must be an int >= 1, got 0"),
    ("range", {"steps": -5}, "steps must be an int >= 1, got -5"),
    ("range", {"batch_size": 0}, "batch_size must be an int >= 1, got 0"),
    ("range", {"fused_block_max_width": -1}, "fused_block_max_width must be an int >= 0, got -1"),
    ("range", {"batch_size": -4}, "batch_size must be an int >= 1, got -4"),
    ("range", {"seed": -1}, "seed must be an int >= 0, got -1"),
    ("range", {"micro_batch_size": -1}, "micro_batch_size must be an int >= 0, got -1"),
    ("range", {"batch_size": 8, "micro_batch_size": 3}, "micro_batch_size must divide batch_size = 8"),
    ("range", {"checkpoint_every": -1}, "checkpoint_every must be an int >= 0, got -1"),
    ("range", {"keep_checkpoints": -2}, "keep_checkpoints must be an int >= 0, got -2"),
    ("range", {"log_every": 0}, "log_every must be an int >= 1, got 0"),
    ("range", {"output_dir": ""}, "output_dir must be a non-empty string"),
    ("range", {"optim": {"decoder_lr": -3e-4}}, "optim.decoder_lr must be a finite number > 0, got -0.0003"),
    ("range", {"optim": {"backbone_lr": 0}}, "optim.backbone_lr must be a finite number > 0, got 0.0"),
    ("range", {"optim": {"decoder_lr": float("nan")}}, "optim.decoder_lr must be a finite number > 0, got nan"),
    ("range", {"optim": {"weight_decay": -0.01}}, "optim.weight_decay must be a finite number >= 0"),
    ("range", {"optim": {"betas": [0.9, 1.0]}}, r"optim.betas\[1\] must be a number in \[0, 1\), got 1.0"),
    ("range", {"optim": {"eps": 0}}, "optim.eps must be a finite number > 0"),
    ("range", {"optim": {"grad_clip": -1}}, "optim.grad_clip must be a finite number >= 0"),
    ("range", {"schedule": {"warmup_steps": -1}}, "schedule.warmup_steps must be an int >= 0"),
    ("range", {"schedule": {"backbone_frozen_steps": -1}}, "schedule.backbone_frozen_steps must be an int >= 0"),
    ("range", {"schedule": {"backbone_warmup_steps": -1}}, "schedule.backbone_warmup_steps must be an int >= 0"),
    ("range", {"schedule": {"timescale": 0}}, "schedule.timescale must be an int >= 1, got 0"),
    ("range", {"schedule": {"cooldown_fraction": 1.0}}, r"schedule.cooldown_fraction must be a number in \[0, 1\), got 1.0"),
    ("range", {"schedule": {"lr_min_factor": -0.1}}, r"schedule.lr_min_factor must be a number in \[0, 1\]"),
    ("range", {"data": {"image_area": 0}}, "data.image_area must be an int >= 1, got 0"),
    ("range", {"data": {"image_area": 9}}, r"data.image_area must give images of at least 4 x 4 pixels at every aspect ratio in \[0.5, 2\]"),
    ("range", {"data": {"high_res_fraction": 0.5, "high_res_area": [12, 900]}}, r"data.high_res_area\[0\] must give images of at least 4 x 4"),
    ("range", {"data": {"num_tokens": 0}}, "data.num_tokens must be an int >= 1, got 0"),
    ("range", {"data": {"num_tokens": 4}}, r"data.num_tokens must give a token grid of at least 3 x 3 \(what the decoder runs on\)"),
    ("range", {"data": {"high_res_fraction": 0.5, "high_res_tokens": [2, 9]}}, r"data.high_res_tokens\[0\] must give a token grid of at least 3 x 3"),
    ("range", {"data": {"high_res_fraction": -0.1}}, r"data.high_res_fraction must be a number in \[0, 1\]"),
    ("range", {"data": {"high_res_area": [100, 0]}}, r"data.high_res_area\[1\] must be an int >= 1, got 0"),
    ("range", {"data": {"high_res_area": [900, 100]}}, r"data.high_res_area must be \[low, high\] with low <= high"),
    ("range", {"data": {"high_res_tokens": [0, 10]}}, r"data.high_res_tokens\[0\] must be an int >= 1"),
    ("range", {"data": {"aspect_ratio_range": [0, 2]}}, r"data.aspect_ratio_range\[0\] must be a finite number > 0, got 0"),
    ("range", {"data": {"aspect_ratio_range": [2, 0.5]}}, r"data.aspect_ratio_range must be \[low, high\] with low <= high"),
    ("range", {"data": {"size_multiple": 0}}, "data.size_multiple must be an int >= 1"),
    ("range", {"data": {"num_workers": -1}}, "data.num_workers must be an int >= 0"),
    ("range", {"data": {"sources": []}}, "data.sources must have at least 1 entry"),
    ("range", {"data": {"sources": [{**SOURCE, "weight": 0}, {**SOURCE, "weight": 0.0}]}}, r"data.sources needs at least one source with weight > 0, got \[0.0, 0.0\]"),
    ("range", {"data": {"sources": [{**SOURCE, "weight": -1}]}}, r"data.sources\[0\].weight must be a finite number >= 0"),
    ("range", {"data": {"sources": [{**SOURCE, "num_scenes": 0}]}}, r"data.sources\[0\].num_scenes must be an int >= 1"),
    ("range", {"data": {"sources": [{**SOURCE, "seed": -3}]}}, r"data.sources\[0\].seed must be an int >= 0"),
    ("range", {"data": {"sources": [{**SOURCE, "name": ""}]}}, r"data.sources\[0\].name must be a non-empty string"),
    ("range", {"loss": {"terms": {"loc4": {"kind": "loc", "num_patches": 0}}}}, "loss.terms.loc4.num_patches must be an int >= 1, got 0"),
    ("range", {"loss": {"terms": {"loc4": {"kind": "loc", "trunc": 0.0}}}}, "loss.terms.loc4.trunc must be a finite number > 0"),
    ("range", {"loss": {"label_weights": {"synthetic": {"glob": -1.0}}}}, "loss.label_weights.synthetic.glob must be a finite number >= 0, got -1.0"),
    ("range", {"loss": {"label_weights": {"synthetic": {"glob": 0.0}}}}, r"data.sources\[0\].label_type must have at least one loss term of weight > 0"),
    ("range", {"eval": {"every": -1}}, "eval.every must be an int >= 0"),
    ("range", {"eval": {"every": 10}}, "eval.sources must have at least 1 entry"),
    ("range", {"eval": {"max_samples": 0}}, "eval.max_samples must be an int >= 1"),
    ("range", {"eval": {"align_resolution": 0}}, "eval.align_resolution must be an int >= 1"),
    ("range", {"eval": {"min_instance_area": -1}}, "eval.min_instance_area must be an int >= 0"),
    ("range", {"eval": {"height": 0, "width": 8}}, "eval.height must be an int >= 1, got 0"),
    ("range", {"eval": {"height": 32}}, "eval.height and width must be given together"),
    ("range", {"eval": {"sources": [{"kind": "moge"}]}}, r"eval.sources\[0\].path is required for kind 'moge'"),
    ("range", {"model": {**MODEL, "num_tokens_range": "ab"}}, "model.num_tokens_range must be a list of 2, got 'ab'"),
    ("range", {"model": {**MODEL, "concat_uv": "no"}}, "model.concat_uv must be a bool"),
    ("fit", {"model": {**MODEL, "encoder": {**MODEL["encoder"], "dim_out": 7}}},
     r"model.points_head.dim_in\[0\] must be 9: SurGe feeds stage 0 7 encoder channels \(encoder.dim_out\) \+ 2 UV"),
    ("file", {"model": {**MODEL, "encoder": {**MODEL["encoder"], "pretrained": True}}}, "model.encoder.weights is required with pretrained: true"),
    ("file", {"model": {**MODEL, "encoder": {**MODEL["encoder"], "pretrained": True, "weights": "/nowhere/dinov2.pth"}}}, "model.encoder.weights must be an existing DINOv2 weights file"),
]


@pytest.mark.parametrize("kind, values, message", KEY_CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(KEY_CASES)])
def test_every_key_is_checked(kind, values, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict({"model": MODEL, **values})


def test_python_built_configs_are_checked_too():
    """validate() does not trust the YAML reader: a TrainConfig built in code goes through the same checks."""
    from surge.train.config import OptimConfig, TrainConfig

    with pytest.raises(ConfigError, match="optim.decoder_lr must be a finite number > 0, got -1"):
        TrainConfig(model=MODEL, optim=OptimConfig(decoder_lr=-1)).validate()
    with pytest.raises(ConfigError, match="steps must be an int, got '10'"):
        TrainConfig(model=MODEL, steps="10").validate()


def test_loss_terms_check_themselves():
    from surge.losses import LossTerm

    with pytest.raises(ValueError, match="num_patches must be an int >= 1, got -2"):
        LossTerm("loc", num_patches=-2)
    config = config_from_dict({"model": MODEL, "loss": {"terms": {"loc4": {"kind": "loc", "num_patches": 8}}}})
    assert config.loss.terms["loc4"] == LossTerm("loc", num_patches=8)


def test_overrides_are_applied_before_the_checks(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"model": MODEL, "batch_size": 8, "micro_batch_size": 4}))
    assert load_config(path, {"steps": 7, "optim.decoder_lr": 1e-3}).steps == 7
    with pytest.raises(ConfigError, match=r"c.yaml with steps=0: steps must be an int >= 1, got 0"):
        load_config(path, {"steps": 0})
    with pytest.raises(ConfigError, match=r"with batch_size=6: micro_batch_size must divide batch_size = 6 .*, got 4"):
        load_config(path, {"batch_size": 6})


def test_unreadable_files_are_named(tmp_path):
    binary = tmp_path / "weights.yaml"
    binary.write_bytes(b"\xff\xfe\x00\x80")
    with pytest.raises(ConfigError, match="weights.yaml: cannot read it as UTF-8 text"):
        load_config(binary)
    with pytest.raises(ConfigError, match="is not a file"):
        load_config(tmp_path)
    listed = tmp_path / "list.yaml"
    listed.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="list.yaml: a training config is a mapping at the top level, got list"):
        load_config(listed)


def test_image_area_must_give_sides_the_data_pipeline_can_make():
    """The smallest image_area accepted is the first whose images, at both ends of the aspect-ratio range,
    have sides >= 4 (the renderer's minimum); every step's plan at that area has such sides."""
    import numpy as np

    from surge.train.data import plan_step

    rng = np.random.default_rng()
    low, high, multiple = float(rng.uniform(0.3, 1.0)), float(rng.uniform(1.0, 3.0)), int(rng.integers(1, 4))

    def shortest(area):  # independent: height at the widest aspect, width at the narrowest, rounded to the multiple
        return min(max(multiple, round(math.sqrt(area / high) / multiple) * multiple),
                   max(multiple, round(math.sqrt(area * low) / multiple) * multiple))

    smallest = next(area for area in range(1, 10_000) if shortest(area) >= 4)
    data = {"aspect_ratio_range": [low, high], "size_multiple": multiple, "high_res_fraction": 0.0, "num_tokens": 1024}
    config = config_from_dict({"model": MODEL, "data": {**data, "image_area": smallest}})
    plans = [plan_step(config.data, [4], 0, step, 50, 1, 50) for step in range(50)]
    assert min(min(plan.height, plan.width) for plan in plans) >= 4
    with pytest.raises(ConfigError, match=rf"data.image_area must give images of at least 4 x 4 pixels .*, got {smallest - 1}"):
        config_from_dict({"model": MODEL, "data": {**data, "image_area": smallest - 1}})
