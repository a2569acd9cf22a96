"""Open the dataset a DataConfig names: real nuScenes / AV2, or the embedded synthetic world."""

from __future__ import annotations

from pathlib import Path

from smv2d.config.schema import DataConfig
from smv2d.data.base import SceneDataset
from smv2d.errors import DataError


def resolve_dataroot(data: DataConfig, progress: bool = True) -> tuple[str, Path, str]:
    """(format, dataroot, version). dataset = synth, or an empty dataroot, means the embedded default world."""
    fmt = "nuscenes" if data.dataset == "synth" else data.dataset
    if data.dataset == "synth" or not data.dataroot:
        from smv2d.data.default_world import WORLDS, default_world
        from smv2d.data.synth.nuscenes_writer import VERSION

        return fmt, default_world(fmt, WORLDS[data.synth_world], progress), VERSION if fmt == "nuscenes" else ""
    return fmt, Path(data.dataroot).expanduser(), data.version


def build_dataset(data: DataConfig, split: str, progress: bool = True) -> SceneDataset:
    fmt, root, version = resolve_dataroot(data, progress)
    if fmt == "nuscenes":
        from smv2d.data.nuscenes_dataset import NuScenesDataset

        return NuScenesDataset(root, version, split, data.point_cloud_range)
    if fmt == "av2":
        from smv2d.data.av2 import AV2Dataset

        return AV2Dataset(root, split, data.point_cloud_range)
    raise DataError(f"unknown dataset {data.dataset!r}; valid: synth, nuscenes, av2")
