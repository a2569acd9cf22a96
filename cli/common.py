"""Helpers shared by the command modules: the console, config resolution and not-yet-built commands."""

from __future__ import annotations

from typing import List, Optional

import typer
from rich.console import Console

from smv2d.config import apply_overrides, resolve
from smv2d.config.schema import ExperimentConfig
from smv2d.errors import NotBuiltError

console = Console()
err_console = Console(stderr=True, soft_wrap=True)

SetOption = typer.Option(
    None, "--set", "-s", metavar="SECTION.FIELD=VALUE",
    help="Override one config field, e.g. --set model.fusion=avg (repeatable; applied in order).",
)


def resolve_config(preset_or_file: str, overrides: Optional[List[str]]) -> ExperimentConfig:
    """A preset name or TOML file, with the --set overrides applied."""
    return apply_overrides(resolve(preset_or_file), overrides or [])


def not_built(command: str, issue: int, what: str) -> None:
    raise NotBuiltError(f"`smv2d {command}` is not built yet: {what} arrives with issue #{issue}")


DatasetOption = typer.Option(None, "--dataset", help="synth / synth-av2 (the embedded world in nuScenes / AV2 format), or nuscenes / av2 with --dataroot (sets data.dataset).")
DatarootOption = typer.Option(None, "--dataroot", help="Dataset root folder (sets data.dataroot).")
VersionOption = typer.Option(None, "--version", help="nuScenes version folder, e.g. v1.0-trainval (sets data.version).")


def _data_overrides(dataset: Optional[str], dataroot: Optional[Path], version: Optional[str]) -> list[str]:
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
    return out
