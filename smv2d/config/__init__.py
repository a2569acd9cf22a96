"""Typed experiment configs, their TOML form, overrides and named presets."""

from smv2d.config.io import apply_overrides, dump, from_dict, from_toml, load, set_fields, to_dict, to_toml
from smv2d.config.presets import PRESET_SUMMARIES, PRESETS, get_preset, resolve
from smv2d.config.schema import (
    SECTIONS,
    DataConfig,
    EvalConfig,
    ExperimentConfig,
    ModelConfig,
    TrainConfig,
    field_docs,
)

__all__ = [
    "SECTIONS",
    "DataConfig",
    "EvalConfig",
    "ExperimentConfig",
    "ModelConfig",
    "TrainConfig",
    "PRESETS",
    "PRESET_SUMMARIES",
    "apply_overrides",
    "dump",
    "field_docs",
    "from_dict",
    "from_toml",
    "get_preset",
    "load",
    "resolve",
    "set_fields",
    "to_dict",
    "to_toml",
]
