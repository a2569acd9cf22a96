"""Write the synthetic world in the nuScenes on-disk format: the 13 JSON tables with their full
fields, keyframe JPEGs for the 6 cameras, LIDAR_TOP point clouds (.pcd.bin), the map PNG and a
`splits.json` with `synth_train` / `synth_val` scene lists."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from PIL import Image

from smv2d.data.classes import ATTRIBUTES, CLASSES, attribute_for
from smv2d.data.synth.render import CameraRender, LidarSweep
from smv2d.data.synth.rigs import NUSCENES_LIDAR_POSITION, NUSCENES_RIG
from smv2d.data.synth.world import SceneSim, WorldConfig, token
from smv2d.geometry import matrix_to_quat_wxyz, yaw_to_quat_wxyz

VERSION = "v1.0-synth"
SPLIT_NAMES = {"train": "synth_train", "val": "synth_val"}
LOCATION = "synth-city"
ANNOTATION_RANGE = 100.0  # metres from the ego within which alive objects are annotated
VISIBILITY = [
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
]


def visibility_token(visible: int, covered: int) -> str:
    fraction = visible / covered if covered > 0 else 0.0
    return "1" if fraction < 0.4 else "2" if fraction < 0.6 else "3" if fraction < 0.8 else "4"


class NuScenesWriter:
    rig = NUSCENES_RIG
    lidar_position = NUSCENES_LIDAR_POSITION
    frame_interval = 0.5

    def __init__(self, root: Path, cfg: WorldConfig, version: str = VERSION):
        self.root, self.cfg, self.version = Path(root), cfg, version
        self.seed = cfg.seed
        self.tables: dict[str, list[dict]] = defaultdict(list)
        self.splits: dict[str, list[str]] = {name: [] for name in SPLIT_NAMES.values()}
        self.channels = [c.name for c in self.rig] + ["LIDAR_TOP"]
        for ch in self.channels:
            (self.root / "samples" / ch).mkdir(parents=True, exist_ok=True)
        self.sensor_tokens = {ch: token(self.seed, "sensor", ch) for ch in self.channels}
        self.category_tokens = {c.category: token(self.seed, "category", c.category) for c in CLASSES}
        self.attribute_tokens = {a: token(self.seed, "attribute", a) for a in ATTRIBUTES}
        self.map_token = token(self.seed, "map", LOCATION)

    def _t(self, *parts) -> str:
        return token(self.seed, *parts)

    def begin_scene(self, scene: SceneSim, split: str) -> None:
        self.scene = scene
        s = scene.index
        self.log_token = self._t("log", s)
        self.log_name = f"synth-{self.seed:04d}-{s:04d}"
        self.tables["log"].append(
            {
                "token": self.log_token,
                "logfile": self.log_name,
                "vehicle": "synth-ego",
                "date_captured": "2018-08-01",
                "location": LOCATION,
            }
        )
        W, H = self.cfg.image_size
        self.calib_tokens = {}
        for cam in self.rig:
            tok = self._t("calibrated_sensor", s, cam.name)
            T = cam.cam_to_ego()
            self.calib_tokens[cam.name] = tok
            self.tables["calibrated_sensor"].append(
                {
                    "token": tok,
                    "sensor_token": self.sensor_tokens[cam.name],
                    "translation": T[:3, 3].tolist(),
                    "rotation": matrix_to_quat_wxyz(T[:3, :3]).tolist(),
                    "camera_intrinsic": cam.intrinsics(W, H).tolist(),
                }
            )
        tok = self._t("calibrated_sensor", s, "LIDAR_TOP")
        self.calib_tokens["LIDAR_TOP"] = tok
        self.tables["calibrated_sensor"].append(
            {
                "token": tok,
                "sensor_token": self.sensor_tokens["LIDAR_TOP"],
                "translation": list(self.lidar_position),
                "rotation": [1.0, 0.0, 0.0, 0.0],
                "camera_intrinsic": [],
            }
        )
        self.sample_tokens = [self._t("sample", s, f) for f in range(scene.num_frames)]
        moving = sum(o.moving for o in scene.objects)
        self.tables["scene"].append(
            {
                "token": self._t("scene", s),
                "log_token": self.log_token,
                "nbr_samples": scene.num_frames,
                "first_sample_token": self.sample_tokens[0],
                "last_sample_token": self.sample_tokens[-1],
                "name": scene.name,
                "description": f"synthetic street, ego {scene.ego_speed:.1f} m/s, {len(scene.objects)} objects "
                f"({moving} moving), {len(scene.occluders)} occluders",
            }
        )
        self.splits[SPLIT_NAMES[split]].append(scene.name)
        self.annotations: dict[int, list[dict]] = defaultdict(list)

    def _link(self, f: int, count: int) -> tuple[str, str]:
        return (self.sample_tokens[f - 1] if f > 0 else "", self.sample_tokens[f + 1] if f + 1 < count else "")

    def write_frame(self, scene: SceneSim, f: int, cameras: dict[str, CameraRender], lidar: LidarSweep) -> None:
        s, ts = scene.index, int(scene.timestamps_us[f])
        prev, nxt = self._link(f, scene.num_frames)
        sample_token = self.sample_tokens[f]
        self.tables["sample"].append(
            {"token": sample_token, "timestamp": ts, "prev": prev, "next": nxt, "scene_token": self._t("scene", s)}
        )
        ego = scene.ego_to_world[f]
        for ch in self.channels:
            pose_token = self._t("ego_pose", s, f, ch)
            self.tables["ego_pose"].append(
                {
                    "token": pose_token,
                    "timestamp": ts,
                    "rotation": matrix_to_quat_wxyz(ego[:3, :3]).tolist(),
                    "translation": ego[:3, 3].tolist(),
                }
            )
            if ch == "LIDAR_TOP":
                filename = f"samples/{ch}/{self.log_name}__{ch}__{ts}.pcd.bin"
                cloud = np.column_stack([lidar.points, lidar.intensity, lidar.ring]).astype(np.float32)
                cloud.tofile(self.root / filename)
                width = height = 0
                fileformat = "pcd"
            else:
                filename = f"samples/{ch}/{self.log_name}__{ch}__{ts}.jpg"
                image = cameras[ch].image
                Image.fromarray(image).save(self.root / filename, quality=92)
                height, width = image.shape[:2]
                fileformat = "jpg"
            self.tables["sample_data"].append(
                {
                    "token": self._t("sample_data", s, f, ch),
                    "sample_token": sample_token,
                    "ego_pose_token": pose_token,
                    "calibrated_sensor_token": self.calib_tokens[ch],
                    "timestamp": ts,
                    "fileformat": fileformat,
                    "is_key_frame": True,
                    "height": height,
                    "width": width,
                    "filename": filename,
                    "prev": self._t("sample_data", s, f - 1, ch) if f > 0 else "",
                    "next": self._t("sample_data", s, f + 1, ch) if f + 1 < scene.num_frames else "",
                }
            )

        ego_xy = ego[:2, 3]
        for obj in scene.objects:
            if not obj.alive[f] or np.linalg.norm(obj.centers[f, :2] - ego_xy) > ANNOTATION_RANGE:
                continue
            visible = sum(c.visible_pixels.get(obj.index, 0) for c in cameras.values())
            covered = sum(c.covered_pixels.get(obj.index, 0) for c in cameras.values())
            speed = float(np.linalg.norm(obj.velocities[f]))
            attribute = attribute_for(obj.class_name, speed, parked=not obj.moving)
            self.annotations[obj.index].append(
                {
                    "token": self._t("sample_annotation", s, f, obj.index),
                    "sample_token": sample_token,
                    "instance_token": self._t("instance", s, obj.index),
                    "visibility_token": visibility_token(visible, covered),
                    "attribute_tokens": [self.attribute_tokens[attribute]] if attribute else [],
                    "translation": obj.centers[f].tolist(),
                    "size": obj.size_wlh.tolist(),
                    "rotation": yaw_to_quat_wxyz(obj.yaws[f]).tolist(),
                    "prev": "",
                    "next": "",
                    "num_lidar_pts": int(lidar.object_points.get(obj.index, 0)),
                    "num_radar_pts": 0,
                }
            )
        if f + 1 == scene.num_frames:
            self._end_scene(scene)

    def _end_scene(self, scene: SceneSim) -> None:
        for obj_index, anns in sorted(self.annotations.items()):
            for a, b in zip(anns, anns[1:]):
                a["next"], b["prev"] = b["token"], a["token"]
            self.tables["sample_annotation"].extend(anns)
            obj = scene.objects[obj_index]
            self.tables["instance"].append(
                {
                    "token": self._t("instance", scene.index, obj_index),
                    "category_token": self.category_tokens[CLASSES[obj.class_index].category],
                    "nbr_annotations": len(anns),
                    "first_annotation_token": anns[0]["token"],
                    "last_annotation_token": anns[-1]["token"],
                }
            )

    def finish(self) -> None:
        t = self.tables
        t["category"] = [
            {
                "token": self.category_tokens[c.category],
                "name": c.category,
                "description": f"synthetic {c.name.replace('_', ' ')}",
                "index": i,
            }
            for i, c in enumerate(CLASSES)
        ]
        t["attribute"] = [
            {"token": self.attribute_tokens[a], "name": a, "description": a.replace(".", " ")} for a in ATTRIBUTES
        ]
        t["visibility"] = [{"token": tok, "level": level, "description": desc} for tok, level, desc in VISIBILITY]
        t["sensor"] = [
            {"token": self.sensor_tokens[ch], "channel": ch, "modality": "lidar" if ch == "LIDAR_TOP" else "camera"}
            for ch in self.channels
        ]
        map_file = f"maps/{self.map_token}.png"
        (self.root / "maps").mkdir(exist_ok=True)
        Image.fromarray(np.full((64, 64), 128, dtype=np.uint8)).save(self.root / map_file)
        t["map"] = [
            {
                "token": self.map_token,
                "log_tokens": [r["token"] for r in t["log"]],
                "category": "semantic_prior",
                "filename": map_file,
            }
        ]
        folder = self.root / self.version
        folder.mkdir(parents=True, exist_ok=True)
        for name in TABLES:
            (folder / f"{name}.json").write_text(json.dumps(t.get(name, []), indent=0))
        (folder / "splits.json").write_text(json.dumps(self.splits, indent=1))


TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
