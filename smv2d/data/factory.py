"""Open the dataset a DataConfig names: real nuScenes / AV2, or the embedded synthetic world."""

from __future__ import annotations

from pathlib import Path

from smv2d.config.schema import DataConfig
from smv2d.data.base import SceneDataset
from smv2d.errors import ConfigError, DataError

SYNTHETIC = {"synth": "nuscenes", "synth-av2": "av2"}
"""The embedded synthetic world's dataset names and their on-disk formats."""


def dataset_format(dataset: str) -> str:
    """The on-disk format (nuscenes or av2) of a ``data.dataset`` name: it fixes the class set."""
    if dataset in SYNTHETIC:
        return SYNTHETIC[dataset]
    if dataset in ("nuscenes", "av2"):
        return dataset
    raise DataError(f"unknown dataset {dataset!r}; valid: synth, synth-av2, nuscenes, av2")


def check_same_classes(trained_on: str, dataset: str, checkpoint) -> None:
    """A checkpoint's head predicts the class set of the format it was trained on; refuse another format's."""
    a, b = dataset_format(trained_on), dataset_format(dataset)
    if a != b:
        from smv2d.data.classes import class_names

        raise ConfigError(
            f"{checkpoint}: trained on data.dataset = {trained_on} ({len(class_names(a))} {a} classes), "
            f"so it cannot be scored on data.dataset = {dataset} ({len(class_names(b))} {b} classes); "
            f"use a {a}-format dataset ({', '.join(k for k, v in SYNTHETIC.items() if v == a)} or {a})"
        )


WORLD_KNOBS = {
    "world_ego_speed": "ego_speed",
    "world_moving_fraction": "moving_fraction",
    "world_new_object_rate": "new_object_rate",
    "world_occluders": "occluders_per_scene",
    "world_seed": "seed",
    "world_orientation_cues": "orientation_cues",
}
"""DataConfig fields -> the WorldConfig knobs they set."""


def world_config(data: DataConfig):
    """The embedded world a config opens: the named world (``data.synth_world``) with the ``data.world_*`` knobs."""
    import dataclasses

    from smv2d.data.default_world import WORLDS

    return dataclasses.replace(WORLDS[data.synth_world], **{w: getattr(data, k) for k, w in WORLD_KNOBS.items()})


def resolve_dataroot(data: DataConfig, progress: bool = True) -> tuple[str, Path, str]:
    """(format, dataroot, version). Only the synthetic names open the embedded world; a real format needs its
    dataroot, and the synthetic ones refuse one (it would be ignored)."""
    fmt = dataset_format(data.dataset)
    if data.dataset in SYNTHETIC:
        if data.dataroot:
            raise ConfigError(
                f"data.dataroot = {data.dataroot!r} with data.dataset = {data.dataset}: the synthetic "
                f"names open the embedded world and take no dataroot; to read a copy on disk (e.g. "
                f"one written by `smv2d data synth --format {fmt}`) use --dataset {fmt} --dataroot DIR"
                + (" --version v1.0-synth" if fmt == "nuscenes" else "")
            )
        from smv2d.data.default_world import default_world
        from smv2d.data.synth.nuscenes_writer import VERSION

        if data.version not in ("", VERSION if fmt == "nuscenes" else ""):
            raise ConfigError(
                f"data.version = {data.version!r} with data.dataset = {data.dataset}: the embedded "
                f"world's version is {VERSION if fmt == 'nuscenes' else 'empty (AV2 has none)'}"
            )

        return fmt, default_world(fmt, world_config(data), progress), VERSION if fmt == "nuscenes" else ""
    changed = [f"data.{k}" for k in WORLD_KNOBS if getattr(data, k) != getattr(DataConfig, k)]
    if changed:
        raise ConfigError(
            f"{', '.join(changed)} set with data.dataset = {data.dataset}: the world_* fields shape the "
            "embedded synthetic world only (data.dataset = synth or synth-av2)"
        )
    if not data.dataroot:
        raise ConfigError(
            f"data.dataroot is empty with data.dataset = {data.dataset}: give --dataroot DIR (the "
            f"{'nuScenes folder that holds ' + (data.version or '<version>') if fmt == 'nuscenes' else 'AV2 folder that holds the split folders'}), "
            f"or use --dataset {'synth' if fmt == 'nuscenes' else 'synth-av2'} for the embedded synthetic world"
        )
    if fmt == "nuscenes" and not data.version:
        raise ConfigError(
            f"data.version is empty with data.dataset = nuscenes ({data.dataroot}): give --version, "
            "e.g. v1.0-trainval, v1.0-mini or v1.0-synth"
        )
    return fmt, Path(data.dataroot).expanduser(), data.version


def build_dataset(data: DataConfig, split: str, progress: bool = True) -> SceneDataset:
    fmt, root, version = resolve_dataroot(data, progress)
    if fmt == "nuscenes":
        from smv2d.data.nuscenes_dataset import NuScenesDataset

        return NuScenesDataset(root, version, split, data.point_cloud_range)
    if fmt == "av2":
        from smv2d.data.av2 import AV2Dataset

        return AV2Dataset(root, split, data.point_cloud_range)
    raise DataError(f"unknown dataset format {fmt!r}")
