"""Training configuration: nested dataclasses read from YAML, every key checked.

An unknown key, a wrong type or a bad value raises ``ConfigError`` naming the dotted key
(``optim.decoder_lr``) and what is allowed. ``docs/training.md`` lists every key; the defaults are the
paper's recipe (appendix C) except where a small run needs otherwise (model size, steps, data).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "DataSource",
    "DataConfig",
    "OptimConfig",
    "ScheduleConfig",
    "LossConfig",
    "EvalConfig",
    "TrainConfig",
    "load_config",
    "config_from_dict",
    "config_to_dict",
]


class ConfigError(ValueError):
    """A configuration problem; the message names the dotted key."""


@dataclass
class DataSource:
    """One training (or evaluation) data set. ``kind``: ``synthetic`` (procedural scenes) or ``moge``
    (a benchmark-format folder at ``path``). ``weight``: its share of the mix. ``cooldown``: whether it is
    still drawn in the final cooldown phase (the paper keeps only high-quality synthetic data)."""

    name: str = "synthetic"
    kind: str = "synthetic"
    path: str | None = None
    num_scenes: int = 1000
    seed: int = 0
    weight: float = 1.0
    label_type: str = "synthetic"
    cooldown: bool = True


@dataclass
class DataConfig:
    """The token-budget schedule: the first ``1 - high_res_fraction`` of training uses images of
    ``image_area`` pixels and ``num_tokens`` encoder tokens; the rest samples the area from
    ``high_res_area`` and the tokens from ``high_res_tokens``. Aspect ratios (width / height) are
    drawn from ``aspect_ratio_range`` for every batch; sides are rounded to ``size_multiple``."""

    sources: list[DataSource] = field(default_factory=lambda: [DataSource()])
    image_area: int = 512 * 512
    num_tokens: int = 1024
    high_res_fraction: float = 0.2
    high_res_area: list[int] = field(default_factory=lambda: [512 * 512, 960 * 960])
    high_res_tokens: list[int] = field(default_factory=lambda: [1024, 2802])
    aspect_ratio_range: list[float] = field(default_factory=lambda: [0.5, 2.0])
    size_multiple: int = 2
    num_workers: int = 0


@dataclass
class OptimConfig:
    decoder_lr: float = 3e-4
    backbone_lr: float = 3e-5
    weight_decay: float = 0.01
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    eps: float = 1e-8
    grad_clip: float = 1.0


@dataclass
class ScheduleConfig:
    """Learning-rate schedule (see ``schedule.py``): linear warmup, rsqrt decay, sqrt cooldown."""

    warmup_steps: int = 1000
    backbone_frozen_steps: int = 1000
    backbone_warmup_steps: int = 1000
    timescale: int = 2400
    cooldown_fraction: float = 0.1
    lr_min_factor: float = 0.01


@dataclass
class LossConfig:
    """``label_weights``: label type -> {term: weight}; ``terms``: term name -> LossTerm fields
    (``kind``, ``level``, ``align_resolution``, ``num_patches``, ``trunc``). Empty: the paper's.
    ``protocol``: the alignment grid rule of L_glob and L_loc, ``moge`` or ``surge`` (docs/metrics.md)."""

    label_weights: dict[str, dict[str, float]] = field(default_factory=dict)
    terms: dict[str, dict[str, Any]] = field(default_factory=dict)
    protocol: str = "moge"


@dataclass
class EvalConfig:
    """Held-out evaluation during training, every ``every`` steps (0: never). ``protocol``: ``moge``
    (MoGe's published evaluation) or ``surge`` (docs/metrics.md)."""

    every: int = 0
    sources: list[DataSource] = field(default_factory=list)
    max_samples: int = 50
    align_resolution: int = 64
    min_instance_area: int = 1000
    height: int | None = None
    width: int | None = None
    protocol: str = "moge"


@dataclass
class TrainConfig:
    """Top level. ``batch_size`` is the global batch (all processes, all accumulation micro-steps);
    ``micro_batch_size`` the per-process forward batch (0: batch_size / world size)."""

    output_dir: str = "runs/surge"
    seed: int = 0
    steps: int = 120000
    batch_size: int = 128
    micro_batch_size: int = 0
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    log_every: int = 10
    device: str = "auto"
    backbone_precision: str = "auto"
    # the encoder's and decoder's blocks recompute their activations in the backward (less memory, ~1 more forward)
    grad_checkpointing: bool = False
    model: dict[str, Any] = field(default_factory=dict)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def validate(self) -> "TrainConfig":
        checks = [
            ("steps", self.steps >= 1, "must be >= 1"),
            ("batch_size", self.batch_size >= 1, "must be >= 1"),
            ("micro_batch_size", self.micro_batch_size >= 0, "must be >= 0 (0: batch_size / world size)"),
            ("checkpoint_every", self.checkpoint_every >= 0, "must be >= 0 (0: only at the end)"),
            ("log_every", self.log_every >= 1, "must be >= 1"),
            ("device", self.device in ("auto", "cpu", "cuda"), "must be auto, cpu or cuda"),
            ("backbone_precision", self.backbone_precision in ("auto", "bf16", "fp32"), "must be auto, bf16 or fp32"),
            ("data.sources", len(self.data.sources) > 0, "needs at least one source"),
            ("data.high_res_fraction", 0 <= self.data.high_res_fraction <= 1, "must be in [0, 1]"),
            ("schedule.cooldown_fraction", 0 <= self.schedule.cooldown_fraction < 1, "must be in [0, 1)"),
            ("schedule.timescale", self.schedule.timescale >= 1, "must be >= 1"),
            ("optim.grad_clip", self.optim.grad_clip >= 0, "must be >= 0 (0: no clipping)"),
            ("loss.protocol", self.loss.protocol in ("moge", "surge"), "must be moge or surge"),
            ("eval.protocol", self.eval.protocol in ("moge", "surge"), "must be moge or surge"),
        ]
        for key, ok, message in checks:
            if not ok:
                raise ConfigError(f"{key} {message}, got {_lookup(self, key)!r}")
        for pair in ("data.high_res_area", "data.high_res_tokens", "data.aspect_ratio_range", "optim.betas"):
            value = _lookup(self, pair)
            if len(value) != 2 or value[0] > value[1]:
                raise ConfigError(f"{pair} must be [low, high] with low <= high, got {value!r}")
        for i, source in enumerate([*self.data.sources, *self.eval.sources]):
            where = f"data.sources[{i}]" if i < len(self.data.sources) else f"eval.sources[{i - len(self.data.sources)}]"
            if source.kind not in ("synthetic", "moge"):
                raise ConfigError(f"{where}.kind must be 'synthetic' or 'moge', got {source.kind!r}")
            if source.kind == "moge" and not source.path:
                raise ConfigError(f"{where}.path is required for kind 'moge' (a benchmark-format folder)")
            if source.weight < 0:
                raise ConfigError(f"{where}.weight must be >= 0, got {source.weight!r}")
        if not self.model:
            raise ConfigError("model is required: the SurGe constructor arguments (encoder, points_head, ...)")
        return self


def _lookup(config, dotted: str):
    value = config
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


def _convert(value: Any, annotation: Any, key: str) -> Any:
    """Checks ``value`` against a (string-free) type annotation, building nested dataclasses."""
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a mapping, got {type(value).__name__}")
        return _build(annotation, value, key)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(annotation)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(value, option, key)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if errors else f"{key}: unexpected value {value!r}")
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be a list, got {type(value).__name__}")
        (item,) = typing.get_args(annotation)
        return [_convert(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a mapping, got {type(value).__name__}")
        _, item = typing.get_args(annotation)
        return {str(k): _convert(v, item, f"{key}.{k}") for k, v in value.items()}
    if annotation is Any:
        return value
    if annotation is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if annotation in (int, str, bool) and isinstance(value, annotation) and not (annotation is int and isinstance(value, bool)):
        return value
    raise ConfigError(f"{key} must be {getattr(annotation, '__name__', annotation)}, got {value!r}")


def _build(cls, values: dict, prefix: str):
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for key in values:
        if key not in known:
            where = f"{prefix}.{key}" if prefix else key
            raise ConfigError(f"unknown config key {where!r}; known keys here: {', '.join(sorted(known))}")
    kwargs = {
        name: _convert(value, hints[name], f"{prefix}.{name}" if prefix else name) for name, value in values.items()
    }
    return cls(**kwargs)


def config_from_dict(values: dict) -> TrainConfig:
    """A validated ``TrainConfig`` from nested plain values (as YAML gives them)."""
    if not isinstance(values, dict):
        raise ConfigError(f"a training config is a mapping at the top level, got {type(values).__name__}")
    return _build(TrainConfig, values, "").validate()


def load_config(path: str | Path) -> TrainConfig:
    """Reads a YAML training config; errors name the file and the key."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        values = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {error}") from error
    try:
        return config_from_dict(values)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from error


def config_to_dict(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)
