"""The shared shape of the dataset adapters: the samples of a split in scene and time order."""

from __future__ import annotations

import abc
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from smv2d.data.projection import project_boxes_2d
from smv2d.data.sample import Frame, GroundTruth, Sample
from smv2d.errors import DataError

DEFAULT_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


class SceneDataset(abc.ABC):
    """Index ``i`` -> :class:`Sample` (current frame, previous frame of the same scene or None, GT).

    ``entries`` lists (scene name, frame key) in scene order and time order within a scene. A scene
    with a single frame is kept: its one sample has ``previous = None``, like every scene start, so
    the model falls back to the monocular prior (documented; tested).
    """

    format: str = "nuscenes"
    """The dataset format, whose class set (``smv2d.data.classes.class_names``) the labels index."""

    def __init__(
        self,
        dataroot: str | Path,
        entries: Sequence[tuple[str, Any]],
        point_cloud_range: Sequence[float] = DEFAULT_RANGE,
    ):
        self.dataroot = Path(dataroot)
        self.entries = list(entries)
        self.point_cloud_range = tuple(point_cloud_range)
        if not self.entries:
            raise DataError(f"{self.dataroot}: the split has no samples")

    # -- implemented by each format ---------------------------------------------------------
    @abc.abstractmethod
    def frame(self, key: Any) -> Frame:
        """The frame (ego pose, cameras) of a frame key."""

    @abc.abstractmethod
    def ground_truth(self, key: Any, frame: Frame) -> GroundTruth:
        """GT boxes of a frame in its ego frame, ``valid`` still to be combined with the range."""

    # -- shared ---------------------------------------------------------------------------
    @property
    def classes(self) -> tuple[str, ...]:
        from smv2d.data.classes import class_names

        return class_names(self.format)

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def scenes(self) -> list[str]:
        return list(dict.fromkeys(scene for scene, _ in self.entries))

    def scene_indices(self) -> dict[str, list[int]]:
        out: dict[str, list[int]] = {}
        for i, (scene, _) in enumerate(self.entries):
            out.setdefault(scene, []).append(i)
        return out

    def index_in_scene(self, i: int) -> int:
        scene = self.entries[i][0]
        j = i
        while j > 0 and self.entries[j - 1][0] == scene:
            j -= 1
        return i - j

    def in_range(self, centers: np.ndarray) -> np.ndarray:
        r = self.point_cloud_range
        return (centers[:, 0] >= r[0]) & (centers[:, 0] <= r[3]) & (centers[:, 1] >= r[1]) & (centers[:, 1] <= r[4])

    def __getitem__(self, i: int) -> Sample:
        if not 0 <= i < len(self.entries):
            raise IndexError(f"sample index {i} out of range for {len(self.entries)} samples")
        scene, key = self.entries[i]
        k = self.index_in_scene(i)
        current = self.frame(key)
        previous = self.frame(self.entries[i - 1][1]) if k > 0 else None
        gt = self.ground_truth(key, current)
        gt.valid = gt.valid & self.in_range(gt.centers)
        project_boxes_2d(gt, current.cameras)
        return Sample(current, previous, gt, k)
