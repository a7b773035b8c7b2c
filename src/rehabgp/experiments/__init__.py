"""Experiments: configuration, the identification and control pipeline, figures, reproduction."""

from rehabgp.experiments.config import (
    ConfigError,
    ExperimentConfig,
    describe_plan,
    load_config,
    validate_config,
)
from rehabgp.experiments.pipeline import run_control, run_identification
from rehabgp.experiments.runner import EXAMPLES, example_config_path, reproduce, run_experiment

__all__ = [
    "EXAMPLES",
    "ConfigError",
    "ExperimentConfig",
    "describe_plan",
    "example_config_path",
    "load_config",
    "reproduce",
    "run_control",
    "run_experiment",
    "run_identification",
    "validate_config",
]
