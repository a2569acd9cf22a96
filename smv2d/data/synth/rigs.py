"""Camera rigs in the real vehicles' layouts (nuScenes: 6 cameras; AV2: 7 ring cameras).

Mount positions and yaw angles approximate the published calibrations; focal lengths are the real
ones rescaled to the requested image width (nuScenes front/side cameras about 65 degrees of
horizontal field of view at 1600 px, the back camera wider; AV2 ring cameras about 62 degrees).
Camera frame: x right, y down, z forward. Ego frame: x forward, y left, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from smv2d.geometry import rot_z, se3

# Rotation taking camera axes to ego axes for a camera looking along ego +x.
_CAM_TO_EGO_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraSpec:
    name: str
    yaw_deg: float
    """Viewing direction in the ego frame, counter-clockwise from forward."""
    position: tuple[float, float, float]
    """Mount position in the ego frame (m)."""
    focal_at_ref: float
    """Focal length (px) at the reference width ``ref_width``."""
    ref_width: int
    portrait: bool = False
    """The image is taller than wide (AV2's ring_front_center): width and height are swapped."""

    def image_size(self, width: int, height: int) -> tuple[int, int]:
        return (height, width) if self.portrait else (width, height)

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        w, h = self.image_size(width, height)
        f = self.focal_at_ref * (width / self.ref_width)
        return np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])

    def cam_to_ego(self) -> np.ndarray:
        return se3(rot_z(np.deg2rad(self.yaw_deg)) @ _CAM_TO_EGO_BASE, self.position)


NUSCENES_RIG: tuple[CameraSpec, ...] = (
    CameraSpec("CAM_FRONT", 0.0, (1.70, 0.00, 1.51), 1266.0, 1600),
    CameraSpec("CAM_FRONT_RIGHT", -55.0, (1.55, -0.49, 1.50), 1260.0, 1600),
    CameraSpec("CAM_BACK_RIGHT", -110.0, (1.04, -0.48, 1.57), 1260.0, 1600),
    CameraSpec("CAM_BACK", 180.0, (0.03, 0.00, 1.57), 800.0, 1600),
    CameraSpec("CAM_BACK_LEFT", 110.0, (1.05, 0.48, 1.56), 1260.0, 1600),
    CameraSpec("CAM_FRONT_LEFT", 55.0, (1.52, 0.49, 1.51), 1260.0, 1600),
)
NUSCENES_LIDAR_POSITION = (0.94, 0.0, 1.84)

AV2_RIG: tuple[CameraSpec, ...] = (
    CameraSpec("ring_front_center", 0.0, (1.63, 0.00, 1.43), 1686.0, 2048, portrait=True),
    CameraSpec("ring_front_left", 45.0, (1.55, 0.26, 1.43), 1686.0, 2048),
    CameraSpec("ring_front_right", -45.0, (1.55, -0.26, 1.43), 1686.0, 2048),
    CameraSpec("ring_side_left", 99.0, (1.10, 0.38, 1.43), 1686.0, 2048),
    CameraSpec("ring_side_right", -99.0, (1.10, -0.38, 1.43), 1686.0, 2048),
    CameraSpec("ring_rear_left", 153.0, (-0.02, 0.26, 1.43), 1686.0, 2048),
    CameraSpec("ring_rear_right", -153.0, (-0.02, -0.26, 1.43), 1686.0, 2048),
)
AV2_LIDAR_POSITION = (1.35, 0.0, 1.98)
