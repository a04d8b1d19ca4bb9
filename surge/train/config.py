"""Training configuration: nested dataclasses read from YAML, every key checked.

An unknown key, a wrong type or a bad value raises ``ConfigError`` naming the dotted key
(``optim.decoder_lr``) and what is allowed. ``docs/training.md`` lists every key; the defaults are the
paper's recipe (appendix C) except where a small run needs otherwise (model size, steps, data).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from surge import validation as check
from surge.losses import DEFAULT_LABEL_WEIGHTS, DEFAULT_TERMS, LossTerm
from surge.metrics import PROTOCOLS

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
    "apply_overrides",
    "config_from_dict",
    "config_to_dict",
]


class ConfigError(ValueError):
    """A configuration problem; the message names the dotted key."""


def _checked(prefix: str, validate) -> None:
    """Runs ``validate()``; a checker's error becomes a ConfigError naming ``prefix.key``."""
    try:
        validate()
    except check.InvalidArgument as error:
        raise ConfigError(str(error.within(prefix) if prefix else error)) from None


def _count(minimum: int):
    return check.at_least(minimum)


# Training fuses the 128^2 stage too (blocks up to 256 channels): one bf16 step at 512 px, batch 1, took
# 51.4 ms at 1.10x ConvStack-L's peak memory against 52.6 ms at 1.27x with the inference default of 128
# (benchmarks/results/decoder_train_nvidia-h200_2026-12-24).
TRAINING_BLOCK_MAX_WIDTH = 256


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

    def validate(self) -> None:
        check.string("name", self.name)
        check.choice("kind", self.kind, ("synthetic", "moge"))
        check.optional(check.string, "path", self.path)
        if self.kind == "moge" and not self.path:
            raise check.InvalidValue("path", "is required for kind 'moge' (a benchmark-format folder)", self.path)
        check.integer_at_least("num_scenes", self.num_scenes, 1)
        check.integer_at_least("seed", self.seed, 0)
        check.non_negative("weight", self.weight)
        check.string("label_type", self.label_type)
        check.boolean("cooldown", self.cooldown)


def image_sides(area: float, aspect_ratio: float, multiple: int) -> tuple[int, int]:
    """(height, width) of a training image of about ``area`` pixels and ``aspect_ratio`` (width / height),
    each side rounded to the nearest multiple of ``multiple`` (at least one multiple)."""
    def rounded(side: float) -> int:
        return max(multiple, int(round(side / multiple)) * multiple)

    return rounded(math.sqrt(area / aspect_ratio)), rounded(math.sqrt(area * aspect_ratio))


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

    def validate(self) -> None:
        check.sequence("sources", self.sources, min_length=1)
        if not any(source.weight > 0 for source in self.sources):
            raise check.InvalidValue("sources", "needs at least one source with weight > 0",
                                     shown=str([source.weight for source in self.sources]))
        check.integer_at_least("image_area", self.image_area, 1)
        check.integer_at_least("num_tokens", self.num_tokens, 1)
        check.in_range("high_res_fraction", self.high_res_fraction, 0, 1)
        check.interval("high_res_area", self.high_res_area, _count(1))
        check.interval("high_res_tokens", self.high_res_tokens, _count(1))
        low, high = check.interval("aspect_ratio_range", self.aspect_ratio_range, check.positive)
        check.integer_at_least("size_multiple", self.size_multiple, 1)
        check.integer_at_least("num_workers", self.num_workers, 0)
        self._check_image_sides(low, high)

    def _check_image_sides(self, low_aspect: float, high_aspect: float) -> None:
        """Every image drawn has sides >= the smallest the data pipeline makes (the synthetic renderer's)."""
        from surge.data.synthetic import MIN_SIDE

        areas = [("image_area", self.image_area)] if self.high_res_fraction < 1 else []
        areas += [("high_res_area[0]", self.high_res_area[0])] if self.high_res_fraction > 0 else []
        for name, area in areas:
            height = image_sides(area, high_aspect, self.size_multiple)[0]  # the shortest height and width drawn
            width = image_sides(area, low_aspect, self.size_multiple)[1]
            if min(height, width) < MIN_SIDE:
                raise check.InvalidValue(
                    name, f"must give images of at least {MIN_SIDE} x {MIN_SIDE} pixels at every aspect ratio in "
                    f"[{low_aspect:g}, {high_aspect:g}] (sides rounded to size_multiple = {self.size_multiple}); it gives "
                    f"{height} rows at {high_aspect:g} and {width} columns at {low_aspect:g}", area)

    def check_token_budgets(self, smallest_grid: tuple[int, int]) -> None:
        """Every token budget in use gives, at every aspect ratio drawn, a grid of at least
        ``smallest_grid`` (what the decoder can run on)."""
        from surge.models.encoder import token_grid

        low, high = self.aspect_ratio_range
        budgets = [("num_tokens", self.num_tokens)]
        if self.high_res_fraction > 0:
            budgets.append(("high_res_tokens[0]", self.high_res_tokens[0]))
        for name, tokens in budgets:
            rows, cols = token_grid(tokens, high)[0], token_grid(tokens, low)[1]  # the narrowest grids drawn
            if rows < smallest_grid[0] or cols < smallest_grid[1]:
                raise check.InvalidValue(
                    name, f"must give a token grid of at least {smallest_grid[0]} x {smallest_grid[1]} (what the "
                    f"decoder runs on) at every aspect ratio in [{low:g}, {high:g}]; it gives {rows} rows at {high:g} "
                    f"and {cols} columns at {low:g}", tokens)


@dataclass
class OptimConfig:
    decoder_lr: float = 3e-4
    backbone_lr: float = 3e-5
    weight_decay: float = 0.01
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    eps: float = 1e-8
    grad_clip: float = 1.0
    # AdamW's fused kernel (one launch for every parameter; the same update to rounding) or its
    # multi-tensor form (False); None: fused on a GPU
    fused: bool | None = None

    def validate(self) -> None:
        check.positive("decoder_lr", self.decoder_lr)
        check.positive("backbone_lr", self.backbone_lr)
        check.non_negative("weight_decay", self.weight_decay)
        check.sequence("betas", self.betas, lambda n, v: check.in_range(n, v, 0, 1, inclusive=(True, False)), length=2)
        check.positive("eps", self.eps)
        check.non_negative("grad_clip", self.grad_clip)
        if self.fused is not None:
            check.boolean("fused", self.fused)


@dataclass
class ScheduleConfig:
    """Learning-rate schedule (see ``schedule.py``): linear warmup, rsqrt decay, sqrt cooldown."""

    warmup_steps: int = 1000
    backbone_frozen_steps: int = 1000
    backbone_warmup_steps: int = 1000
    timescale: int = 2400
    cooldown_fraction: float = 0.1
    lr_min_factor: float = 0.01

    def validate(self) -> None:
        for name in ("warmup_steps", "backbone_frozen_steps", "backbone_warmup_steps"):
            check.integer_at_least(name, getattr(self, name), 0)
        check.integer_at_least("timescale", self.timescale, 1)
        check.in_range("cooldown_fraction", self.cooldown_fraction, 0, 1, inclusive=(True, False))
        check.in_range("lr_min_factor", self.lr_min_factor, 0, 1)


@dataclass
class LossConfig:
    """``label_weights``: label type -> {term: weight}; ``terms``: term name -> LossTerm fields
    (``kind``, ``level``, ``align_resolution``, ``num_patches``, ``trunc``). Empty: the paper's.
    ``protocol``: the alignment grid rule of L_glob and L_loc, ``moge`` or ``surge`` (docs/metrics.md)."""

    label_weights: dict[str, dict[str, float]] = field(default_factory=dict)
    terms: dict[str, LossTerm] = field(default_factory=dict)
    protocol: str = "moge"

    def effective_terms(self) -> dict[str, LossTerm]:
        return {**DEFAULT_TERMS, **self.terms}

    def effective_label_weights(self) -> dict[str, dict[str, float]]:
        return self.label_weights or {label: dict(weights) for label, weights in DEFAULT_LABEL_WEIGHTS.items()}

    def validate(self) -> None:
        check.choice("protocol", self.protocol, PROTOCOLS)
        for name, term in check.mapping("terms", self.terms).items():
            if not isinstance(term, LossTerm):
                raise check.InvalidType(f"terms.{name}", "must be a LossTerm (kind, level, align_resolution, ...)", term)
        terms = self.effective_terms()
        for label, weights in check.mapping("label_weights", self.label_weights).items():
            for name, weight in check.mapping(f"label_weights.{label}", weights).items():
                check.non_negative(f"label_weights.{label}.{name}", weight)
                if name not in terms:
                    raise check.InvalidValue(f"label_weights.{label}.{name}", f"names no loss term (terms: {', '.join(terms)})",
                                             weight)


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

    def validate(self) -> None:
        check.integer_at_least("every", self.every, 0)
        check.choice("protocol", self.protocol, PROTOCOLS)
        check.sequence("sources", self.sources, min_length=1 if self.every else 0)
        check.integer_at_least("max_samples", self.max_samples, 1)
        check.integer_at_least("align_resolution", self.align_resolution, 1)
        check.integer_at_least("min_instance_area", self.min_instance_area, 0)
        check.optional(check.integer_at_least, "height", self.height, 1)
        check.optional(check.integer_at_least, "width", self.width, 1)
        if (self.height is None) != (self.width is None):
            raise check.InvalidValue("height and width", "must be given together (or neither)",
                                     shown=f"height={self.height!r}, width={self.width!r}")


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
    # NAD blocks up to this width run as one fused block (its backward recomputes it from the block
    # input: less memory); None: TRAINING_BLOCK_MAX_WIDTH for a NAD decoder; 0 keeps the model's own
    # default (128, the inference setting)
    fused_block_max_width: int | None = None
    model: dict[str, Any] = field(default_factory=dict)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def validate(self) -> "TrainConfig":
        """Checks every key (types, ranges, how keys fit together); raises ConfigError naming the first bad one."""
        _checked("", self._validate_top_level)
        for prefix, sources in (("data.sources", self.data.sources), ("eval.sources", self.eval.sources)):
            if not isinstance(sources, (list, tuple)):
                raise ConfigError(f"{prefix} must be a list, got {check.show(sources)}")
            for i, source in enumerate(sources):
                if not isinstance(source, DataSource):
                    raise ConfigError(f"{prefix}[{i}] must be a DataSource (a mapping in YAML), got {check.show(source)}")
                _checked(f"{prefix}[{i}]", source.validate)
        for prefix, section in (("data", self.data), ("optim", self.optim), ("schedule", self.schedule),
                                ("loss", self.loss), ("eval", self.eval)):
            _checked(prefix, section.validate)
        _checked("", self._validate_label_types)
        _checked("model", self._validate_model)
        return self

    def _validate_top_level(self) -> None:
        check.string("output_dir", self.output_dir)
        check.integer_at_least("seed", self.seed, 0)
        check.integer_at_least("steps", self.steps, 1)
        check.integer_at_least("batch_size", self.batch_size, 1)
        check.integer_at_least("micro_batch_size", self.micro_batch_size, 0)
        if self.micro_batch_size and self.batch_size % self.micro_batch_size:
            raise check.InvalidValue("micro_batch_size", f"must divide batch_size = {self.batch_size} (0: batch_size / processes)",
                                     self.micro_batch_size)
        check.integer_at_least("checkpoint_every", self.checkpoint_every, 0)
        check.integer_at_least("keep_checkpoints", self.keep_checkpoints, 0)
        check.integer_at_least("log_every", self.log_every, 1)
        check.choice("device", self.device, ("auto", "cpu", "cuda"))
        check.choice("backbone_precision", self.backbone_precision, ("auto", "bf16", "fp32"))
        check.boolean("grad_checkpointing", self.grad_checkpointing)
        if self.fused_block_max_width is not None:
            check.integer_at_least("fused_block_max_width", self.fused_block_max_width, 0)

    def _validate_label_types(self) -> None:
        weights = self.loss.effective_label_weights()
        for i, source in enumerate(self.data.sources):
            name = f"data.sources[{i}].label_type"
            if source.label_type not in weights:
                raise check.InvalidValue(name, f"must be a label type of loss.label_weights ({', '.join(weights)})",
                                         source.label_type)
            if not any(w > 0 for w in weights[source.label_type].values()):
                raise check.InvalidValue(name, "must have at least one loss term of weight > 0 in loss.label_weights",
                                         source.label_type)

    def _validate_model(self) -> None:
        """Builds the model on the meta device (no memory, no weights read): every constructor check runs."""
        import torch

        from surge.inference.checks import minimum_token_grid
        from surge.models.surge import SurGe

        if not self.model:
            raise check.InvalidValue("", "is required: the SurGe constructor arguments (encoder, points_head, ...)",
                                     self.model)
        model = check.mapping("", self.model)
        encoder = check.mapping("encoder", model.get("encoder"))
        if check.boolean("encoder.pretrained", encoder.get("pretrained", False)):
            weights = encoder.get("weights")
            if weights is None:
                raise check.InvalidValue("encoder.weights", "is required with pretrained: true (a local DINOv2 weights file)",
                                         weights)
            if not Path(check.string("encoder.weights", weights)).expanduser().is_file():
                raise check.InvalidValue("encoder.weights", "must be an existing DINOv2 weights file (pretrained: true)",
                                         weights)
        with torch.device("meta"):
            built = SurGe(**check.keywords("", {**model, "encoder": {**encoder, "pretrained": False}}, SurGe))
        smallest_grid = minimum_token_grid(built.points_head)
        _checked("data", lambda: self.data.check_token_budgets(smallest_grid))


def _lookup(config, dotted: str):
    value = config
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


_SCALARS = {
    int: check.integer,
    float: lambda key, value: check.real(key, value, finite=False),  # NaN and inf reach the range checks
    str: lambda key, value: check.string(key, value, empty=True),
    bool: check.boolean,
}


def _convert(value: Any, annotation: Any, key: str) -> Any:
    """Checks ``value`` against a (string-free) type annotation, building nested dataclasses."""
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        return _build(annotation, _checked_value(check.mapping, key, value), key)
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
        (item,) = typing.get_args(annotation)
        return [_convert(v, item, f"{key}[{i}]") for i, v in enumerate(_checked_value(check.sequence, key, value))]
    if origin is dict:
        _, item = typing.get_args(annotation)
        return {str(k): _convert(v, item, f"{key}.{k}") for k, v in _checked_value(check.mapping, key, value).items()}
    if annotation is Any:
        return value
    return _checked_value(_SCALARS[annotation], key, value)


def _checked_value(checker, key: str, value):
    try:
        return checker(key, value)
    except check.InvalidArgument as error:
        raise ConfigError(str(error)) from None


def _build(cls, values: dict, prefix: str):
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for key in values:
        if key not in known:
            where = f"{prefix}.{key}" if prefix else key
            raise ConfigError(f"unknown config key {where!r}; known keys here: {', '.join(sorted(known))}")
    for f in dataclasses.fields(cls):
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING and f.name not in values:
            raise ConfigError(f"{prefix}.{f.name} is required ({cls.__name__} has no default for it)")
    kwargs = {
        name: _convert(value, hints[name], f"{prefix}.{name}" if prefix else name) for name, value in values.items()
    }
    try:
        return cls(**kwargs)
    except check.InvalidArgument as error:  # a class that checks itself (LossTerm)
        raise ConfigError(str(error.within(prefix) if prefix else error)) from None


def config_from_dict(values: dict) -> TrainConfig:
    """A validated ``TrainConfig`` from nested plain values (as YAML gives them)."""
    if not isinstance(values, dict):
        raise ConfigError(f"a training config is a mapping at the top level, got {type(values).__name__}")
    return _build(TrainConfig, values, "").validate()


def apply_overrides(values: dict, overrides: dict[str, Any]) -> dict:
    """``values`` with each dotted key of ``overrides`` set (``{"optim.decoder_lr": 1e-3}``), before any check."""
    values = dict(values)
    for dotted, value in overrides.items():
        target = values
        *parents, last = dotted.split(".")
        for part in parents:
            target[part] = dict(target.get(part) or {})
            target = target[part]
        target[last] = value
    return values


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Reads a YAML training config, applies ``overrides`` (dotted keys, e.g. the command line's
    ``--steps``) and only then checks everything; errors name the file, the overrides and the key."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist" if not path.exists() else f"config {path} is not a file")
    try:
        values = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read it as UTF-8 text: {error}") from error
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {_yaml_problem(error)}") from error
    values = {} if values is None else values
    where = str(path)
    if overrides:
        if not isinstance(values, dict):
            raise ConfigError(f"{path}: a training config is a mapping at the top level, got {type(values).__name__}")
        values = apply_overrides(values, overrides)
        where += " with " + ", ".join(f"{key}={value!r}" for key, value in overrides.items())
    try:
        return config_from_dict(values)
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from error


def _yaml_problem(error) -> str:
    """A YAML error on one line: what is wrong and where (line and column, from 1)."""
    mark, problem = getattr(error, "problem_mark", None), getattr(error, "problem", None)
    if mark is not None and problem:
        context = getattr(error, "context", None)
        return f"{problem} at line {mark.line + 1}, column {mark.column + 1}" + (f" ({context})" if context else "")
    return " ".join(str(error).split())


def config_to_dict(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)
