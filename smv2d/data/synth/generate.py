"""`smv2d data synth`: simulate scenes, render every camera and the lidar, hand each frame to a format
writer (nuScenes or AV2), and publish the dataset atomically (a crash never leaves a half dataset
that looks complete)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Protocol

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from smv2d.data.synth.render import CameraRender, LidarSweep, cast_lidar, render_camera, solids_at
from smv2d.data.synth.rigs import CameraSpec
from smv2d.data.synth.world import GENERATOR_VERSION, SceneSim, WorldConfig, simulate_scene
from smv2d.errors import DataError
from smv2d.geometry import se3

MANIFEST = "smv2d_world.json"
FORMATS = ("nuscenes", "av2")


class FormatWriter(Protocol):
    rig: tuple[CameraSpec, ...]
    lidar_position: tuple[float, float, float]
    frame_interval: float

    def begin_scene(self, scene: SceneSim, split: str) -> None: ...

    def write_frame(self, scene: SceneSim, frame: int, cameras: dict[str, CameraRender], lidar: LidarSweep) -> None: ...

    def finish(self) -> None: ...


def writer_class(fmt: str) -> type:
    if fmt == "nuscenes":
        from smv2d.data.synth.nuscenes_writer import NuScenesWriter

        return NuScenesWriter
    if fmt == "av2":
        from smv2d.data.synth.av2_writer import AV2Writer

        return AV2Writer
    raise DataError(f"unknown dataset format {fmt!r}; valid formats: {', '.join(FORMATS)}")


def make_writer(fmt: str, root: Path, cfg: WorldConfig) -> FormatWriter:
    return writer_class(fmt)(root, cfg)


def frame_interval(fmt: str) -> float:
    """Seconds between annotated frames of a format (its writer's: 0.5 nuScenes keyframes, 0.1 AV2 sweeps)."""
    return writer_class(fmt).frame_interval


def scene_splits(cfg: WorldConfig) -> list[str]:
    """'train' or 'val' per scene: the last ceil(val_fraction * scenes) scenes are validation."""
    n_val = max(1, int(np.ceil(cfg.val_fraction * cfg.scenes)))
    n_val = min(n_val, cfg.scenes - 1)
    return ["train"] * (cfg.scenes - n_val) + ["val"] * n_val


def render_frame(writer: FormatWriter, scene: SceneSim, frame: int, cfg: WorldConfig):
    solids = solids_at(scene, frame)
    ego = scene.ego_to_world[frame]
    W, H = cfg.image_size
    cams = {
        cam.name: render_camera(
            scene, frame, solids, cam.intrinsics(W, H), ego @ cam.cam_to_ego(), cam.image_size(W, H)
        )
        for cam in writer.rig
    }
    lidar = cast_lidar(scene, solids, ego @ se3(np.eye(3), writer.lidar_position))
    return cams, lidar


def generate(fmt: str, out: str | Path, cfg: WorldConfig, overwrite: bool = False, progress: bool = True) -> Path:
    """Write a synthetic dataset in format ``fmt`` to ``out``; returns ``out``."""
    if fmt not in FORMATS:
        raise DataError(f"unknown dataset format {fmt!r}; valid formats: {', '.join(FORMATS)}")
    cfg = dataclasses.replace(cfg, frame_interval=frame_interval(fmt))
    out = Path(out)
    if out.exists() and not overwrite:
        raise DataError(f"{out} already exists; pass --overwrite to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        writer = make_writer(fmt, tmp, cfg)
        splits = scene_splits(cfg)
        columns = [
            TextColumn("[bold]synth {task.fields[fmt]}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("frames"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        ]
        with Progress(*columns, disable=not progress, transient=False) as bar:
            task = bar.add_task("frames", total=cfg.scenes * cfg.frames, fmt=fmt)
            for s in range(cfg.scenes):
                scene = simulate_scene(cfg, s)
                writer.begin_scene(scene, splits[s])
                for f in range(scene.num_frames):
                    cams, lidar = render_frame(writer, scene, f, cfg)
                    writer.write_frame(scene, f, cams, lidar)
                    bar.advance(task)
        writer.finish()
        manifest = {
            "generator_version": GENERATOR_VERSION,
            "format": fmt,
            "world": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()},
            "frames": cfg.scenes * cfg.frames,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        if out.exists():
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, trash)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def read_manifest(root: str | Path) -> dict | None:
    path = Path(root) / MANIFEST
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
