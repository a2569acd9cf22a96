"""The sample contract every dataset adapter yields (docs/design.md#data-contract).

A sample is the current frame plus the previous frame of the same scene (None at a scene start).
Ego frame: x forward, y left, z up. Camera frame: x right, y down, z forward. Sizes are (w, l, h)
as nuScenes stores them (AV2's length/width/height are converted on the way in and out).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CameraView:
    name: str
    image_path: str
    K: np.ndarray  # (3, 3) intrinsics at the stored image size
    cam_to_ego: np.ndarray  # (4, 4)
    image_size: tuple[int, int]  # (width, height) of the stored image
    image: np.ndarray | None = None  # (H, W, 3) uint8 once loaded


@dataclass
class Frame:
    token: str  # nuScenes sample token; AV2 "<log_id>/<lidar timestamp_ns>"
    scene: str  # scene name / log id
    timestamp: float  # seconds
    ego_to_global: np.ndarray  # (4, 4)
    cameras: list[CameraView]


@dataclass
class GroundTruth:
    """Boxes in the current ego frame."""

    centers: np.ndarray  # (N, 3)
    sizes: np.ndarray  # (N, 3) w, l, h
    yaws: np.ndarray  # (N,)
    velocities: np.ndarray  # (N, 2) vx, vy in the ego frame (m/s)
    labels: np.ndarray  # (N,) index into smv2d.data.classes.CLASS_NAMES
    valid: np.ndarray  # (N,) bool: observed (lidar points > 0) and inside the evaluation range
    instance_ids: list[str] = field(default_factory=list)  # instance token / track uuid per box
    boxes2d: list[np.ndarray] = field(default_factory=list)  # per camera: (K, 4) x1, y1, x2, y2 pixels
    boxes2d_index: list[np.ndarray] = field(default_factory=list)  # per camera: (K,) index of the 3D box

    @staticmethod
    def empty() -> "GroundTruth":
        return GroundTruth(
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros((0, 2)),
            np.zeros(0, dtype=np.int64),
            np.zeros(0, dtype=bool),
        )

    def __len__(self) -> int:
        return len(self.labels)


@dataclass
class Sample:
    current: Frame
    previous: Frame | None  # None at a scene start (the temporal memory is reset)
    gt: GroundTruth
    index_in_scene: int

    @property
    def is_scene_start(self) -> bool:
        return self.previous is None


@dataclass
class Detections:
    """3D detections of one sample in its current ego frame (what the model outputs, what writers read)."""

    centers: np.ndarray  # (N, 3)
    sizes: np.ndarray  # (N, 3) w, l, h
    yaws: np.ndarray  # (N,)
    velocities: np.ndarray  # (N, 2) ego frame
    scores: np.ndarray  # (N,)
    labels: np.ndarray  # (N,) index into CLASS_NAMES

    def __len__(self) -> int:
        return len(self.scores)

    @staticmethod
    def from_ground_truth(gt: "GroundTruth", only_valid: bool = True) -> "Detections":
        """Perfect detections (score 1), e.g. to check an evaluator end to end."""
        keep = gt.valid if only_valid else np.ones(len(gt), dtype=bool)
        return Detections(
            gt.centers[keep],
            gt.sizes[keep],
            gt.yaws[keep],
            gt.velocities[keep],
            np.ones(int(keep.sum())),
            gt.labels[keep],
        )
