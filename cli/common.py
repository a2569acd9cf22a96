"""Helpers shared by the command modules: the console, config resolution and not-yet-built commands."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from smv2d.config import apply_overrides, resolve
from smv2d.config.schema import ExperimentConfig
from smv2d.errors import NotBuiltError

console = Console()
err_console = Console(stderr=True, soft_wrap=True)

SetOption = typer.Option(
    None,
    "--set",
    "-s",
    metavar="SECTION.FIELD=VALUE",
    help="Override one config field, e.g. --set model.fusion=avg (repeatable; applied in order).",
)


def resolve_config(preset_or_file: str, overrides: Optional[List[str]]) -> ExperimentConfig:
    """A preset name or TOML file, with the --set overrides applied."""
    return apply_overrides(resolve(preset_or_file), overrides or [])


def not_built(command: str, issue: int, what: str) -> None:
    raise NotBuiltError(f"`smv2d {command}` is not built yet: {what} arrives with issue #{issue}")


DatasetOption = typer.Option(
    None,
    "--dataset",
    help="synth / synth-av2 (the embedded world in nuScenes / AV2 format), or nuscenes / av2 with --dataroot (sets data.dataset).",
)
DatarootOption = typer.Option(None, "--dataroot", help="Dataset root folder (sets data.dataroot).")
VersionOption = typer.Option(None, "--version", help="nuScenes version folder, e.g. v1.0-trainval (sets data.version).")


SPLITS_OF = {
    "v1.0-trainval": ("train", "val"),
    "v1.0-mini": ("mini_train", "mini_val"),
    "v1.0-synth": ("synth_train", "synth_val"),
}
"""The train / val splits the shortcuts select with a nuScenes version (AV2: the folders train / val)."""


def _data_overrides(dataset: Optional[str], dataroot: Optional[Path], version: Optional[str]) -> list[str]:
    """--set lines of the --dataset / --dataroot / --version shortcuts. They also select the format's usual
    train / val splits (AV2: train, val; nuScenes by version: train / val, mini_train / mini_val,
    synth_train / synth_val), which an explicit --set data.train_split / data.val_split overrides."""
    out = []
    if dataset:
        out.append(f"data.dataset={dataset}")
        if dataset in ("av2", "synth-av2") and not version:
            out.append("data.version=")
        if dataset in ("synth", "synth-av2") and not dataroot:
            out.append("data.dataroot=")
    if dataroot:
        out.append(f"data.dataroot={dataroot}")
    if version:
        out.append(f"data.version={version}")
    splits = (
        ("train", "val")
        if dataset in ("av2", "synth-av2")
        else SPLITS_OF["v1.0-synth"]
        if dataset == "synth"
        else SPLITS_OF.get(version or "")
        if dataset in (None, "nuscenes")
        else None
    )
    if splits:
        out += [f"data.train_split={splits[0]}", f"data.val_split={splits[1]}"]
    return out
