"""Project 3D ground-truth boxes into each camera: the 2D boxes the 2D detector trains on."""

from __future__ import annotations

import numpy as np

from smv2d.data.sample import CameraView, GroundTruth
from smv2d.geometry import box_corners, invert_se3, transform_points

MIN_BOX_SIDE = 2.0  # pixels: smaller projections are not kept as 2D boxes


def project_boxes_2d(gt: GroundTruth, cameras: list[CameraView], only_valid: bool = True) -> None:
    """Fill ``gt.boxes2d`` / ``gt.boxes2d_index``: per camera, the clipped image-space extent of each
    box in front of it (edges crossing the near plane are clipped, as in geometry.project_box_to_image)."""
    keep = gt.valid if only_valid else np.ones(len(gt), dtype=bool)
    gt.boxes2d, gt.boxes2d_index = projected_boxes(gt, cameras, keep)


def projected_boxes(gt: GroundTruth, cameras: list[CameraView], keep: np.ndarray) -> tuple[list, list]:
    """Per camera: the 2D boxes (K, 4) of the objects with ``keep`` true that it sees, and their indices (K,)."""
    from smv2d.geometry import project_box_to_image

    all_boxes, all_index = [], []
    for cam in cameras:
        ego_to_cam = invert_se3(cam.cam_to_ego)
        boxes, index = [], []
        for i in range(len(gt)):
            if not keep[i]:
                continue
            corners = transform_points(ego_to_cam, box_corners(gt.centers[i], gt.sizes[i], gt.yaws[i]))
            box = project_box_to_image(corners, cam.K, cam.image_size)
            if box is not None and min(box[2] - box[0], box[3] - box[1]) >= MIN_BOX_SIDE:
                boxes.append(box)
                index.append(i)
        all_boxes.append(np.asarray(boxes, dtype=np.float64).reshape(-1, 4))
        all_index.append(np.asarray(index, dtype=np.int64))
    return all_boxes, all_index
