"""`smv2d data`: generate the synthetic world, locate the embedded default and check a copy."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import List, Optional

import typer

from smv2d.cli.common import (
    DatarootOption,
    DatasetOption,
    SetOption,
    VersionOption,
    _data_overrides,
    console,
    resolve_config,
)
from smv2d.errors import ConfigError

app = typer.Typer(
    help="Generate the synthetic world (nuScenes / AV2 format), locate the embedded default and check a copy.",
    no_args_is_help=True,
    rich_markup_mode=None,  # help text as written (rich markup would eat "[data]")
)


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
    image_size: str = typer.Option(
        "800x450", help="Rendered camera image size WIDTHxHEIGHT (1600x900 is nuScenes' own)."
    ),
    objects: int = typer.Option(40, help="Annotated objects per scene (the first ten: one of each class)."),
    ego_speed: float = typer.Option(8.0, help="Mean ego speed in m/s (the temporal-stereo baseline)."),
    ego_speed_spread: float = typer.Option(0.5, help="Relative spread of the per-scene ego speed."),
    moving_fraction: float = typer.Option(0.5, help="Probability that an object of a movable class moves."),
    size_spread: float = typer.Option(0.1, help="Relative std of object sizes (monocular depth ambiguity)."),
    ground_grade: float = typer.Option(0.03, help="Largest ground slope (objects at varying heights)."),
    new_object_rate: float = typer.Option(0.15, help="Fraction of objects appearing mid-scene."),
    occluders: int = typer.Option(8, help="Static unannotated occluders per scene."),
    orientation_cues: str = typer.Option(
        "faces",
        help="What shows the heading: faces (marked front / back faces) or "
        "two-tone (also the front half lighter, the back half darker; ours).",
    ),
    val_fraction: float = typer.Option(0.25, help="Fraction of scenes in the validation split."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing folder (atomically)."),
) -> None:
    """Write a procedurally generated dataset in the nuScenes or AV2 on-disk format."""
    from smv2d.data.synth.generate import generate
    from smv2d.data.synth.world import WorldConfig
    from smv2d.utils.io import check_writable

    cfg = WorldConfig(
        scenes=scenes,
        frames=frames,
        seed=seed,
        image_size=parse_size(image_size),
        objects_per_scene=objects,
        ego_speed=ego_speed,
        ego_speed_spread=ego_speed_spread,
        moving_fraction=moving_fraction,
        size_spread=size_spread,
        ground_grade=ground_grade,
        new_object_rate=new_object_rate,
        occluders_per_scene=occluders,
        val_fraction=val_fraction,
        orientation_cues=orientation_cues,
    )
    check_writable(out, "--out")
    start = time.perf_counter()
    generate(fmt, out, cfg, overwrite=overwrite)
    seconds = time.perf_counter() - start
    n = scenes * frames
    console.print(
        f"wrote {fmt} world to {out}: {scenes} scenes, {n} frames in {seconds:.1f} s ({n / seconds:.2f} frames/s)"
    )


@app.command("default")
def default(fmt: str = typer.Option("nuscenes", "--format", "-f", help="nuscenes or av2.")) -> None:
    """Print the embedded default world's folder, generating it first if needed."""
    from smv2d.data.default_world import CACHE_ENV, default_world

    root = default_world(fmt)
    console.print(f"{root}  (cache root from ${CACHE_ENV}, default ~/.cache/smv2d)")


@app.command("check")
def check(
    preset: str = typer.Argument("synth-cpu", help="Preset or .toml whose [data] section names the dataset."),
    overrides: Optional[List[str]] = SetOption,
    dataset: Optional[str] = DatasetOption,
    dataroot: Optional[Path] = DatarootOption,
    version: Optional[str] = VersionOption,
    split: str = typer.Option("", help="Split to read (default: the config's val_split)."),
    out: Path = typer.Option(Path("work_dirs/data_check"), help="Where the GT results and the evaluator's output go."),
) -> None:
    """Read a split through its adapter, count boxes per class and score the GT with the official evaluator."""
    from rich.table import Table

    from smv2d.data.check import check_images, read_split
    from smv2d.data.factory import build_dataset, resolve_dataroot
    from smv2d.engine.evaluate import check_evaluable, official_scores
    from smv2d.errors import DataError
    from smv2d.utils.io import check_writable, output_folder

    cfg = resolve_config(preset, [*_data_overrides(dataset, dataroot, version), *(overrides or [])])
    fmt, root, version = resolve_dataroot(cfg.data)
    split = split or cfg.data.val_split
    # every box the evaluator scores counts, whatever the model's reference-point range
    reach = 60.0 if fmt == "nuscenes" else cfg.eval.av2_max_range + 10.0
    ds = build_dataset(
        dataclasses.replace(cfg.data, point_cloud_range=(-reach, -reach, -10.0, reach, reach, 10.0)), split
    )
    check_evaluable(fmt, ds)  # what the official evaluator needs beyond training (e.g. LIDAR_TOP), before reading
    check_writable(out, "--out")
    console.print(f"[bold]{fmt}[/] {root} {version} split {split}: {len(ds.scenes)} scenes, {len(ds)} samples")
    counts, items = read_split(ds)
    table = Table(title="ground truth per class")
    for column in counts.columns:
        table.add_column(column, justify="left" if column == "class" else "right")
    for row in counts.itertuples(index=False):
        table.add_row(*map(str, row))
    console.print(table)
    skipped = getattr(ds, "not_evaluated", None)
    if skipped is not None:
        from smv2d.data.av2 import NOT_EVALUATED

        console.print(
            "annotations outside AV2's 26 evaluation categories, neither read nor scored: "
            + (", ".join(f"{n} {c}" for c, n in skipped.items()) or "none")
            + f" (of {', '.join(NOT_EVALUATED)})",
            highlight=False,
        )
    bad, rescaled = check_images([frame for frame, _ in items])
    if bad:
        for path, what in bad:
            console.print(f"[red]{path}[/]: {what}", highlight=False)
        raise DataError(
            f"{len(bad)} of the split's images cannot be used (listed above); first: {bad[0][0]}: {bad[0][1]}"
        )
    n = sum(len(frame.cameras) for frame, _ in items)
    if rescaled:
        console.print(
            f"{len(rescaled)} of {n} camera images are uniformly rescaled copies of their recorded size "
            f"(e.g. {rescaled[0]}): read as such, with the recorded intrinsics"
        )
    else:
        console.print(f"all {n} camera images decode at their recorded sizes")
    with output_folder(out / split):  # a failure leaves no empty or partial folder behind
        metrics = official_scores(fmt, ds, items, out / split)[1]
    console.print(
        "official evaluator on the ground truth itself: "
        + ", ".join(f"{k} {v:.4f}" for k, v in metrics.items() if isinstance(v, float) and "/" not in k)
    )
    console.print(f"evaluator output in {out / split}")
