"""Write the synthetic world in the Argoverse 2 sensor-dataset layout, `<root>/<split>/<log_id>/`:
annotations.feather (ego frame at the lidar timestamps), city_SE3_egovehicle.feather, the calibration
tables, the 7 ring cameras' JPEGs, lidar sweeps in the ego frame and a minimal map (one drivable-area
polygon, a ground-height raster and its Sim(2)), with the column names, dtypes and file names av2 0.3.6
reads. Cameras are rendered at the lidar timestamp, so every image has its sweep's timestamp."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image
from scipy.spatial import ConvexHull

from smv2d.data.av2 import write_feather
from smv2d.data.classes import CLASSES
from smv2d.data.synth.render import CameraRender, LidarSweep
from smv2d.data.synth.rigs import AV2_LIDAR_POSITION, AV2_RIG
from smv2d.data.synth.world import SceneSim, WorldConfig, token
from smv2d.geometry import box_corners, invert_se3, matrix_to_quat_wxyz, rot_z, transform_points

ANNOTATION_RANGE = 150.0  # metres from the ego within which alive objects are annotated (AV2's eval range)
CITY = "SYN"  # the city code in the map file names (the real ones are ATX, DTW, MIA, PAO, PIT, WDC)
GROUND_RESOLUTION_M = 0.3  # AV2's ground-height raster cell size
ROAD_MARGIN_M = 3.0  # the drivable area reaches this far beyond the ego path and every annotated box
JPEG_QUALITY = 92
LIDARS = ("up_lidar", "down_lidar")  # av2's Sweep reads both poses; the synthetic rig has one lidar

POSE_COLUMNS = ["qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"]
ANNOTATION_DTYPES = {
    "timestamp_ns": np.int64,
    "track_uuid": str,
    "category": str,
    **{c: np.float32 for c in ("length_m", "width_m", "height_m", *POSE_COLUMNS)},
    "num_interior_pts": np.int64,
}


def av2_uuid(seed: int, *parts) -> str:
    """A deterministic uuid-shaped id (AV2's log ids and track uuids look like this)."""
    return str(uuid.UUID(hex=token(seed, *parts)))


def log_id_for(seed: int, scene_index: int) -> str:
    return av2_uuid(seed, "av2_log", scene_index)


def _pose_row(T: np.ndarray) -> list[float]:
    return [*matrix_to_quat_wxyz(T[:3, :3]).tolist(), *T[:3, 3].tolist()]


class AV2Writer:
    rig = AV2_RIG
    lidar_position = AV2_LIDAR_POSITION
    frame_interval = 0.1

    def __init__(self, root: Path, cfg: WorldConfig):
        self.root, self.cfg, self.seed = Path(root), cfg, cfg.seed

    def begin_scene(self, scene: SceneSim, split: str) -> None:
        self.log_id = log_id_for(self.seed, scene.index)
        self.log_dir = self.root / split / self.log_id
        for cam in self.rig:
            (self.log_dir / "sensors" / "cameras" / cam.name).mkdir(parents=True, exist_ok=True)
        (self.log_dir / "sensors" / "lidar").mkdir(parents=True, exist_ok=True)
        (self.log_dir / "map").mkdir(parents=True, exist_ok=True)
        self._write_calibration()
        self.poses: list[list] = []
        self.annotations: list[dict] = []
        self.map_points: list[np.ndarray] = []  # xy in the city frame that the drivable area must cover

    def _write_calibration(self) -> None:
        folder = self.log_dir / "calibration"
        folder.mkdir(parents=True, exist_ok=True)
        lidar_to_ego = np.eye(4)
        lidar_to_ego[:3, 3] = self.lidar_position
        sensors = [(cam.name, cam.cam_to_ego()) for cam in self.rig] + [(name, lidar_to_ego) for name in LIDARS]
        extrinsics = pd.DataFrame(
            [[name, *_pose_row(T)] for name, T in sensors], columns=["sensor_name", *POSE_COLUMNS]
        )
        write_feather(extrinsics, folder / "egovehicle_SE3_sensor.feather")
        W, H = self.cfg.image_size
        rows = []
        for cam in self.rig:
            K, (w, h) = cam.intrinsics(W, H), cam.image_size(W, H)
            # the rendered images are undistorted, as AV2's are: k1 = k2 = k3 = 0
            rows.append([cam.name, K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0, 0.0, 0.0, h, w])
        intrinsics = pd.DataFrame(
            rows, columns=["sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "k3", "height_px", "width_px"]
        )
        write_feather(intrinsics, folder / "intrinsics.feather")

    def write_frame(self, scene: SceneSim, f: int, cameras: dict[str, CameraRender], lidar: LidarSweep) -> None:
        ts = int(scene.timestamps_us[f]) * 1000
        ego = scene.ego_to_world[f]
        for name, render in cameras.items():
            path = self.log_dir / "sensors" / "cameras" / name / f"{ts}.jpg"
            Image.fromarray(render.image).save(path, quality=JPEG_QUALITY)
        self._write_sweep(ts, lidar)
        self.poses.append([ts, *_pose_row(ego)])
        self.map_points.append(ego[:2, 3][None])
        self._annotate(scene, f, ts, lidar)
        if f + 1 == scene.num_frames:
            self._end_scene(scene)

    def _write_sweep(self, ts: int, lidar: LidarSweep) -> None:
        xyz = lidar.points + np.asarray(self.lidar_position)  # the lidar is mounted unrotated: ego = lidar + t
        sweep = pd.DataFrame(
            {
                "x": xyz[:, 0].astype(np.float16),
                "y": xyz[:, 1].astype(np.float16),
                "z": xyz[:, 2].astype(np.float16),
                "intensity": lidar.intensity.astype(np.uint8),
                "laser_number": lidar.ring.astype(np.uint8),
                # the ray caster casts a whole sweep at its timestamp: no per-point time offsets
                "offset_ns": np.zeros(len(xyz), dtype=np.uint32),
            }
        )
        write_feather(sweep, self.log_dir / "sensors" / "lidar" / f"{ts}.feather")

    def _annotate(self, scene: SceneSim, f: int, ts: int, lidar: LidarSweep) -> None:
        ego = scene.ego_to_world[f]
        world_to_ego = invert_se3(ego)
        for obj in scene.objects:
            if not obj.alive[f] or np.linalg.norm(obj.centers[f, :2] - ego[:2, 3]) > ANNOTATION_RANGE:
                continue
            R = world_to_ego[:3, :3] @ rot_z(obj.yaws[f])
            qw, qx, qy, qz = matrix_to_quat_wxyz(R)
            tx, ty, tz = transform_points(world_to_ego, obj.centers[f])
            w, l, h = obj.size_wlh
            self.annotations.append(
                {
                    "timestamp_ns": ts,
                    "track_uuid": av2_uuid(self.seed, "av2_track", scene.index, obj.index),
                    "category": CLASSES[obj.class_index].av2_category,
                    "length_m": l,
                    "width_m": w,
                    "height_m": h,
                    "qw": qw,
                    "qx": qx,
                    "qy": qy,
                    "qz": qz,
                    "tx_m": tx,
                    "ty_m": ty,
                    "tz_m": tz,
                    "num_interior_pts": int(lidar.object_points.get(obj.index, 0)),
                }
            )
            self.map_points.append(box_corners(obj.centers[f], obj.size_wlh, obj.yaws[f])[:, :2])

    def _end_scene(self, scene: SceneSim) -> None:
        annotations = pd.DataFrame(self.annotations, columns=list(ANNOTATION_DTYPES)).astype(ANNOTATION_DTYPES)
        write_feather(annotations, self.log_dir / "annotations.feather")
        poses = pd.DataFrame(self.poses, columns=["timestamp_ns", *POSE_COLUMNS])
        write_feather(poses, self.log_dir / "city_SE3_egovehicle.feather")
        self._write_map(scene)

    def _write_map(self, scene: SceneSim) -> None:
        """One drivable-area polygon (the convex hull of the ego path and every annotated box, plus a margin),
        no lanes or crossings, and the ground plane rasterised at AV2's resolution."""
        points = np.concatenate(self.map_points)
        angles = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
        circle = ROAD_MARGIN_M * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        grown = (points[:, None, :] + circle[None]).reshape(-1, 2)
        hull = np.round(grown[ConvexHull(grown).vertices], 2)  # AV2 quantises map vertices to 1 cm
        boundary = [{"x": float(x), "y": float(y), "z": float(round(scene.ground_z(x, y), 2))} for x, y in hull]
        vector_map = {
            "pedestrian_crossings": {},
            "lane_segments": {},
            "drivable_areas": {"1": {"id": 1, "area_boundary": boundary}},
        }
        folder = self.log_dir / "map"
        map_number = int(token(self.seed, "av2_map", scene.index)[:5], 16)
        (folder / f"log_map_archive_{self.log_id}____{CITY}_city_{map_number}.json").write_text(json.dumps(vector_map))
        self._write_ground_height(scene, hull.min(axis=0) - 10.0, hull.max(axis=0) + 10.0, folder)

    def _write_ground_height(self, scene: SceneSim, lo: np.ndarray, hi: np.ndarray, folder: Path) -> None:
        from av2.geometry.sim2 import Sim2

        lo = np.floor(lo)
        cols, rows = np.ceil((hi - lo) / GROUND_RESOLUTION_M).astype(int)
        x = lo[0] + (np.arange(cols) + 0.5) * GROUND_RESOLUTION_M
        y = lo[1] + (np.arange(rows) + 0.5) * GROUND_RESOLUTION_M
        height = scene.ground_z(x[None, :], y[:, None]).astype(np.float16)  # row = y, column = x, as av2 indexes
        np.save(folder / f"{self.log_id}_ground_height_surface____{CITY}.npy", height)
        # array coordinates = s * (city + t): the raster's origin at (lo), one cell per GROUND_RESOLUTION_M
        Sim2(R=np.eye(2), t=-lo, s=1.0 / GROUND_RESOLUTION_M).save_as_json(
            folder / f"{self.log_id}___img_Sim2_city.json"
        )

    def finish(self) -> None:
        """Nothing is shared between logs: each log is complete once its last frame is written."""
