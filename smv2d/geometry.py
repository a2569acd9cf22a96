"""Rigid transforms, quaternions (w, x, y, z as nuScenes and AV2 store them) and projection helpers."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def quat_wxyz_to_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(3, 3) -> (4,), or a stack (..., 3, 3) -> (..., 4) in one call (scipy per matrix costs ~0.5 ms)."""
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()[..., [3, 0, 1, 2]]
    return np.where(q[..., :1] >= 0, q, -q)  # one canonical sign


def yaw_to_quat_wxyz(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])


def rot_z(yaw) -> np.ndarray:
    """(3, 3) for a scalar yaw, (..., 3, 3) for an array of them."""
    c, s = np.cos(yaw), np.sin(yaw)
    zero, one = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)], -2)


def se3(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def se3_from_quat(q_wxyz, t) -> np.ndarray:
    return se3(quat_wxyz_to_matrix(q_wxyz), t)


def invert_se3(T: np.ndarray) -> np.ndarray:
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (..., 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def yaw_of(R: np.ndarray) -> float:
    """Heading of a rotation: the angle of its x axis in the xy plane."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def box_corners(center, size_wlh, yaw) -> np.ndarray:
    """(8, 3) corners of a box in the frame of its centre (x along length, y along width, z up).

    Order as nuScenes' Box.corners(): the first four face forward (+x), the last four face back."""
    w, l, h = size_wlh
    x = l / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1])
    y = w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    z = h / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    return np.stack([x, y, z], axis=1) @ rot_z(yaw).T + np.asarray(center)


def project_box_to_image(corners_cam: np.ndarray, K: np.ndarray, image_wh, near: float = 0.1):
    """Axis-aligned 2D box (x1, y1, x2, y2) of a 3D box given its corners in the camera frame.

    Edges crossing the near plane are clipped there (so a box partly behind the camera still gets
    the correct extent of its visible part); the result is clipped to the image. None when the box
    is entirely behind the camera or outside the image."""
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    pts = [c for c in corners_cam if c[2] > near]
    for a, b in edges:
        za, zb = corners_cam[a, 2], corners_cam[b, 2]
        if (za > near) != (zb > near):
            s = (near - za) / (zb - za)
            pts.append(corners_cam[a] + s * (corners_cam[b] - corners_cam[a]))
    if not pts:
        return None
    pts = np.asarray(pts)
    uv = pts @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    w, h = image_wh
    x1, y1 = np.clip(uv.min(axis=0), 0, [w, h])
    x2, y2 = np.clip(uv.max(axis=0), 0, [w, h])
    if x2 - x1 <= 0 or y2 - y1 <= 0:
        return None
    return np.array([x1, y1, x2, y2])
