"""Training: YAML config, learning-rate schedule, the data-parallel trainer, evaluation, a captured step."""

from .captured_step import CapturedStep
from .config import ConfigError, TrainConfig, config_from_dict, load_config
from .schedule import LRSchedule, parameter_groups
from .trainer import Trainer, latest_checkpoint, load_checkpoint_model, train

__all__ = [
    "CapturedStep", "ConfigError", "TrainConfig", "config_from_dict", "load_config", "LRSchedule", "parameter_groups",
    "Trainer", "latest_checkpoint", "load_checkpoint_model", "train",
]
