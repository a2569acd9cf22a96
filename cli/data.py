"""`smv2d data`: generate the synthetic world and locate the embedded default."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from smv2d.cli.common import console
from smv2d.errors import ConfigError

app = typer.Typer(help="Generate the synthetic world (nuScenes / AV2 format) and locate the embedded default.",
                  no_args_is_help=True)

_W = None  # WorldConfig defaults, read lazily so `smv2d --help` stays fast


def _defaults():
    global _W
    if _W is None:
        from smv2d.data.synth.world import WorldConfig

        _W = WorldConfig()
    return _W


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--image-size {text!r}: expected WIDTHxHEIGHT, e.g. 1600x900") from None
    return w, h


@app.command("synth")
def synth(
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write (must not exist unless --overwrite)."),
    fmt: str = typer.Option("nuscenes", "--format", "-f", help="On-disk format: nuscenes or av2."),
    scenes: int = typer.Option(10, help="Number of scenes."),
    frames: int = typer.Option(20, help="Annotated frames per scene (2 Hz nuScenes keyframes; 10 Hz AV2 sweeps)."),
    seed: int = typer.Option(0, help="Random seed; the same seed gives byte-identical output."),
    image_size: str = typer.Option("800x450", help="Rendered camera image size WIDTHxHEIGHT (1600x900 is nuScenes' own)."),
    objects: int = typer.Option(40, help="Annotated objects per scene (the first ten: one of each class)."),
    ego_speed: float = typer.Option(8.0, help="Mean ego speed in m/s (the temporal-stereo baseline)."),
    ego_speed_spread: float = typer.Option(0.5, help="Relative spread of the per-scene ego speed."),
    moving_fraction: float = typer.Option(0.5, help="Probability that an object of a movable class moves."),
    size_spread: float = typer.Option(0.1, help="Relative std of object sizes (monocular depth ambiguity)."),
    ground_grade: float = typer.Option(0.03, help="Largest ground slope (objects at varying heights)."),
    new_object_rate: float = typer.Option(0.15, help="Fraction of objects appearing mid-scene."),
    occluders: int = typer.Option(8, help="Static unannotated occluders per scene."),
    val_fraction: float = typer.Option(0.25, help="Fraction of scenes in the validation split."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing folder (atomically)."),
) -> None:
    """Write a procedurally generated dataset in the nuScenes or AV2 on-disk format."""
    from smv2d.data.synth.generate import generate
    from smv2d.data.synth.world import WorldConfig

    cfg = WorldConfig(scenes=scenes, frames=frames, seed=seed, image_size=parse_size(image_size),
                      objects_per_scene=objects, ego_speed=ego_speed, ego_speed_spread=ego_speed_spread,
                      moving_fraction=moving_fraction, size_spread=size_spread, ground_grade=ground_grade,
                      new_object_rate=new_object_rate, occluders_per_scene=occluders, val_fraction=val_fraction)
    start = time.perf_counter()
    generate(fmt, out, cfg, overwrite=overwrite)
    seconds = time.perf_counter() - start
    n = scenes * frames
    console.print(f"wrote {fmt} world to {out}: {scenes} scenes, {n} frames in {seconds:.1f} s "
                  f"({n / seconds:.2f} frames/s)")


@app.command("default")
def default(fmt: str = typer.Option("nuscenes", "--format", "-f", help="nuscenes or av2.")) -> None:
    """Print the embedded default world's folder, generating it first if needed."""
    from smv2d.data.default_world import CACHE_ENV, default_world

    root = default_world(fmt)
    console.print(f"{root}  (cache root from ${CACHE_ENV}, default ~/.cache/smv2d)")
