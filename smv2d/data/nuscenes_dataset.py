"""nuScenes-format data (real nuScenes or the synthetic world) through ``nuscenes.nuscenes.NuScenes``;
results back out as the official results JSON, scored by the devkit's ``DetectionEval``."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from smv2d.data.base import DEFAULT_RANGE, SceneDataset
from smv2d.data.classes import CLASS_INDEX, CLASS_NAMES, attribute_for
from smv2d.data.sample import CameraView, Detections, Frame, GroundTruth
from smv2d.errors import DataError
from smv2d.geometry import invert_se3, matrix_to_quat_wxyz, rot_z, se3_from_quat, yaw_of
from smv2d.utils.once import warn_once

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
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
MAX_BOXES_PER_SAMPLE = 500  # the devkit's limit
REQUIRED_FIELDS = {
    "category": ("name",),
    "attribute": ("name",),
    "instance": ("category_token",),
    "sensor": ("channel", "modality"),
    "calibrated_sensor": ("sensor_token", "translation", "rotation", "camera_intrinsic"),
    "ego_pose": ("translation", "rotation", "timestamp"),
    "scene": ("name", "first_sample_token", "log_token"),
    "sample": ("timestamp", "scene_token", "prev", "next"),
    "sample_data": (
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "filename",
        "width",
        "height",
        "is_key_frame",
        "timestamp",
        "prev",
        "next",
    ),
    "sample_annotation": (
        "sample_token",
        "instance_token",
        "translation",
        "size",
        "rotation",
        "num_lidar_pts",
        "num_radar_pts",
        "attribute_tokens",
        "prev",
        "next",
    ),
}
"""Fields of each table that the devkit's indexing, our loader or DetectionEval read (besides 'token')."""


def open_nuscenes(dataroot: str | Path, version: str):
    """``NuScenes(version, dataroot)`` with the checks the devkit would only fail on with an AssertionError."""
    root = Path(dataroot)
    if not root.is_dir():
        raise DataError(f"{root}: nuScenes dataroot does not exist")
    folder = root / version
    if not folder.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise DataError(f"{folder}: version folder not found (versions here: {', '.join(found) or 'none'})")
    for table in TABLES:
        if not (folder / f"{table}.json").is_file():
            raise DataError(f"{folder / (table + '.json')}: nuScenes table missing")
    from nuscenes.nuscenes import NuScenes

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
    except (AssertionError, KeyError, ValueError, TypeError, AttributeError, IndexError) as e:
        culprit = _malformed_table(folder)
        if culprit:
            raise DataError(culprit) from None
        raise DataError(f"{folder}: the devkit cannot load this version: {type(e).__name__}: {e}") from None
    for table in TABLES:  # the devkit accepts e.g. an object for a list, or a record without a field it does not
        problem = _records_problem(folder / f"{table}.json", getattr(nusc, table))  # index, and fails at first use
        if problem:
            raise DataError(problem)
    return nusc


def _records_problem(path: Path, records: Any) -> str | None:
    """Why a table is not a list of records with a 'token' and the table's ``REQUIRED_FIELDS``, naming the
    table, the record and the field."""
    if not isinstance(records, list):
        return f"{path}: expected a JSON list of records, found a {type(records).__name__}"
    required = {"token", *REQUIRED_FIELDS.get(path.stem, ())}
    for i, r in enumerate(records):
        if not isinstance(r, dict):
            return f"{path}: record {i} is a {type(r).__name__}, not an object"
        if not required <= r.keys():
            lacking = sorted(required - r.keys())
            return f"{path}: record {r.get('token', i)!r} lacks the field(s) {', '.join(lacking)}"
    return None


def _malformed_table(folder: Path) -> str | None:
    """After the devkit failed: the first table that is not a JSON list of records with a 'token' (and, for a
    record that points at another table with ``<table>_token``, a token that exists there), as one line."""
    tables: dict[str, list] = {}
    for table in TABLES:
        path = folder / f"{table}.json"
        try:
            records = json.loads(path.read_text())
        except ValueError as e:
            return f"{path}: not valid JSON ({e})"
        problem = _records_problem(path, records)
        if problem:
            return problem
        tables[table] = records
    tokens = {t: {r["token"] for r in records} for t, records in tables.items()}
    for table, records in tables.items():
        for r in records:
            for key, value in r.items():
                other = key[: -len("_token")] if key.endswith("_token") else None
                if other in tokens and value and value not in tokens[other]:
                    return (
                        f"{folder / (table + '.json')}: record {r['token']!r} has {key} = {value!r}, "
                        f"which is not a token of {other}.json"
                    )
    return None


OFFICIAL_SPLITS_OF_VERSION = {
    "v1.0-trainval": ("train", "val", "train_detect", "train_track"),
    "v1.0-mini": ("mini_train", "mini_val"),
    "v1.0-test": ("test",),
}
"""The devkit's official splits that select scenes of each official version (nuscenes.utils.splits)."""


def split_scenes(nusc, split: str) -> list[str]:
    """Scene names of a split: a key of ``<version>/splits.json`` or one of the devkit's official splits of an
    official version. A copy whose version is not an official one (e.g. the synthetic world) has its own
    scenes, which may be named like official ones: an official split name would select the wrong scenes, so
    it is refused there."""
    custom = Path(nusc.dataroot) / nusc.version / "splits.json"
    names: dict[str, list[str]] = {}
    if custom.is_file():
        try:
            names.update(json.loads(custom.read_text()))
        except ValueError as e:
            raise DataError(f"{custom}: not valid JSON: {e}") from None
    from nuscenes.utils.splits import create_splits_scenes

    official = create_splits_scenes(verbose=False)
    usable = OFFICIAL_SPLITS_OF_VERSION.get(nusc.version, ())
    where = f"{nusc.dataroot}/{nusc.version}"
    valid = ", ".join([*(n for n in names if n not in official), *usable]) or "none"
    if split in names and split in official:  # the devkit's evaluator reads official names first
        raise DataError(
            f"{custom}: defines split {split!r}, which is also an official nuScenes split name; the "
            f"devkit's evaluator would take the official scenes instead of these; rename it "
            f"(e.g. {'my_' + split!r}); valid here: {valid}"
        )
    if split in names:
        return list(names[split])
    if split in usable:
        return list(official[split])
    if split in official:
        if nusc.version in OFFICIAL_SPLITS_OF_VERSION:
            raise DataError(
                f"split {split!r} is an official nuScenes split of another version than {nusc.version} "
                f"({where}); valid here: {valid}"
            )
        raise DataError(
            f"split {split!r} is an official nuScenes split, but {where} is not an official version "
            f"(its scenes are its own, even where named like official ones); valid here: {valid}"
        )
    raise DataError(f"unknown split {split!r} for {where}; valid: {valid}")


def ego_frame_data(sample: dict, where: Path) -> str:
    """The sample_data token whose ego pose is the sample's ego frame: LIDAR_TOP's (as mmdet3d); a camera-only
    copy without LIDAR_TOP records uses its first camera's (CAM_FRONT first), said once per copy."""
    if "LIDAR_TOP" in sample["data"]:
        return sample["data"]["LIDAR_TOP"]
    channel = next((c for c in CAMERAS if c in sample["data"]), None)
    if channel is None:
        raise DataError(f"{where}: sample {sample['token']!r} has neither a LIDAR_TOP nor a camera sample_data record")
    warn_once(
        ("no lidar", str(where)),
        f"{where}: sample {sample['token']!r} has no LIDAR_TOP sample_data; its ego "
        f"frame is the ego pose of {channel} (said once for this copy)",
    )
    return sample["data"][channel]


class NuScenesDataset(SceneDataset):
    """Samples of a nuScenes split in scene order; the ego frame is the LIDAR_TOP ego pose (as mmdet3d), or
    the first camera's on a copy without lidar records (``ego_frame_data``). No lidar file is read."""

    def __init__(
        self,
        dataroot: str | Path,
        version: str,
        split: str,
        point_cloud_range: Sequence[float] = DEFAULT_RANGE,
        nusc=None,
    ):
        self.nusc = nusc or open_nuscenes(dataroot, version)
        self.version, self.split = version, split
        wanted = set(split_scenes(self.nusc, split))
        entries = []
        for scene in self.nusc.scene:
            if scene["name"] not in wanted:
                continue
            tok = scene["first_sample_token"]
            while tok:
                entries.append((scene["name"], tok))
                tok = self.nusc.get("sample", tok)["next"]
        if not entries:
            raise DataError(f"{Path(dataroot) / version}: split {split!r} has no samples in this version")
        super().__init__(dataroot, entries, point_cloud_range)

    def _pose(self, sd: dict) -> np.ndarray:
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        return se3_from_quat(pose["rotation"], pose["translation"])

    def frame(self, key: str) -> Frame:
        sample = self.nusc.get("sample", key)
        ego_to_global = self._pose(self.nusc.get("sample_data", ego_frame_data(sample, self.dataroot / self.version)))
        global_to_ego = invert_se3(ego_to_global)
        cameras = []
        for channel in CAMERAS:
            if channel not in sample["data"]:
                continue
            sd = self.nusc.get("sample_data", sample["data"][channel])
            calib = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            cam_to_own_ego = se3_from_quat(calib["rotation"], calib["translation"])
            # the camera's own ego pose can differ from the lidar's by a few ms: express it in the lidar ego frame
            cam_to_ego = global_to_ego @ self._pose(sd) @ cam_to_own_ego
            path = self.dataroot / sd["filename"]
            if not path.is_file():
                raise DataError(f"{path}: image missing (sample {key}, {channel})")
            cameras.append(
                CameraView(
                    channel,
                    str(path),
                    np.asarray(calib["camera_intrinsic"], dtype=np.float64),
                    cam_to_ego,
                    (int(sd["width"]), int(sd["height"])),
                )
            )
        scene = self.nusc.get("scene", sample["scene_token"])["name"]
        return Frame(key, scene, sample["timestamp"] / 1e6, ego_to_global, cameras)

    def ground_truth(self, key: str, frame: Frame) -> GroundTruth:
        from nuscenes.eval.detection.utils import category_to_detection_name

        sample = self.nusc.get("sample", key)
        global_to_ego = invert_se3(frame.ego_to_global)
        R_inv = global_to_ego[:3, :3]
        rows = []
        for ann_token in sample["anns"]:
            ann = self.nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None:
                continue
            box_to_global = se3_from_quat(ann["rotation"], ann["translation"])
            box_to_ego = global_to_ego @ box_to_global
            velocity = self.nusc.box_velocity(ann_token)[:2]
            velocity = np.nan_to_num(velocity, nan=0.0)
            v_ego = R_inv[:2, :2] @ velocity
            rows.append(
                (
                    box_to_ego[:3, 3],
                    ann["size"],
                    yaw_of(box_to_ego[:3, :3]),
                    v_ego,
                    CLASS_INDEX[name],
                    ann["num_lidar_pts"] + ann["num_radar_pts"] > 0,
                    ann["instance_token"],
                )
            )
        if not rows:
            return GroundTruth.empty()
        centers, sizes, yaws, vels, labels, valid, ids = zip(*rows)
        return GroundTruth(
            np.array(centers),
            np.array(sizes, dtype=np.float64),
            np.array(yaws),
            np.array(vels),
            np.array(labels, dtype=np.int64),
            np.array(valid, dtype=bool),
            list(ids),
        )


def detections_to_nuscenes(items: Sequence[tuple[Frame, Detections]], meta: dict[str, Any] | None = None) -> dict:
    """The official results dict: global frame, sizes (w, l, h), wxyz quaternions, <= 500 boxes per sample."""
    results: dict[str, list[dict]] = {}
    for frame, det in items:
        T = frame.ego_to_global
        order = np.argsort(-det.scores, kind="stable")[:MAX_BOXES_PER_SAMPLE]
        if len(order) == 0:
            results[frame.token] = []
            continue
        centers = np.asarray(det.centers, dtype=np.float64)[order] @ T[:3, :3].T + T[:3, 3]
        quats = matrix_to_quat_wxyz(T[:3, :3] @ rot_z(np.asarray(det.yaws, dtype=np.float64)[order]))
        velocities = np.asarray(det.velocities, dtype=np.float64)[order] @ T[:2, :2].T
        boxes = []
        for k, i in enumerate(order):
            v = velocities[k]
            name = CLASS_NAMES[int(det.labels[i])]
            boxes.append(
                {
                    "sample_token": frame.token,
                    "translation": centers[k].tolist(),
                    "size": det.sizes[i].tolist(),
                    "rotation": quats[k].tolist(),
                    "velocity": v.tolist(),
                    "detection_name": name,
                    "detection_score": float(det.scores[i]),
                    "attribute_name": attribute_for(name, float(np.hypot(*v))),
                }
            )
        results[frame.token] = boxes
    meta = {
        "use_camera": True,
        "use_lidar": False,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
        **(meta or {}),
    }
    return {"meta": meta, "results": results}


def write_nuscenes_results(path: str | Path, results: dict) -> Path:
    from smv2d.utils.io import atomic_write_text

    return atomic_write_text(Path(path), json.dumps(results))


def orientation_error_mod_pi(evaluator) -> float | None:
    """Ours: mAOE with the orientation compared modulo pi (a box turned by 180 degrees counts as right), so that it
    separates "the axis is learnt" from "front and back are told apart". The devkit's own matching and TP metric
    (its accumulate at the TP distance threshold, calc_tp) with its yaw_diff at period pi, averaged over the classes
    whose orientation the devkit scores (all but traffic_cone); None without any."""
    import numpy as np
    from nuscenes.eval.detection import algo

    cfg, original = evaluator.cfg, algo.yaw_diff
    algo.yaw_diff = lambda gt, pred, period=2 * np.pi: original(gt, pred, period=np.pi)
    try:
        errors = [
            algo.calc_tp(
                algo.accumulate(evaluator.gt_boxes, evaluator.pred_boxes, name, cfg.dist_fcn_callable, cfg.dist_th_tp),
                cfg.min_recall,
                "orient_err",
            )
            for name in cfg.class_names
            if name != "traffic_cone"
        ]
    finally:
        algo.yaw_diff = original
    errors = [e for e in errors if not np.isnan(e)]
    return float(np.mean(errors)) if errors else None


def evaluate_nuscenes(
    results_path: str | Path, nusc, eval_set: str, output_dir: str | Path, config_name: str = "detection_cvpr_2019"
) -> dict:
    """Run the devkit's DetectionEval (no example plots, no curves); returns metrics_summary.json's dict."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    try:
        config = config_factory(config_name)
    except Exception as e:  # the devkit raises a bare AssertionError for an unknown name
        raise DataError(f"unknown nuScenes detection config {config_name!r}: {e}") from None
    results = json.loads(Path(results_path).read_text())
    placeholder = None
    if results.get("results") and not any(results["results"].values()):
        # The devkit cannot read a results file without a single box ("Invalid box type: None"). Give it one
        # placeholder box 100 km away: its class-range filter drops it, so the scores are the devkit's own for
        # an empty submission (mAP 0, every TP error 1). The user's results file is left as written.
        token = next(iter(results["results"]))
        ego = nusc.get(
            "ego_pose", nusc.get("sample_data", nusc.get("sample", token)["data"]["LIDAR_TOP"])["ego_pose_token"]
        )
        box = {
            "sample_token": token,
            "translation": [ego["translation"][0] + 1e5, ego["translation"][1], 0.0],
            "size": [1.0, 1.0, 1.0],
            "rotation": [1.0, 0.0, 0.0, 0.0],
            "velocity": [0.0, 0.0],
            "detection_name": "car",
            "detection_score": 0.0,
            "attribute_name": "vehicle.parked",
        }
        placeholder = output_dir / ".results_nusc.placeholder.json"
        placeholder.write_text(json.dumps({**results, "results": {**results["results"], token: [box]}}))
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            evaluator = DetectionEval(
                nusc,
                config=config,
                result_path=str(placeholder or results_path),
                eval_set=eval_set,
                output_dir=str(output_dir),
                verbose=False,
            )
            summary = evaluator.main(plot_examples=0, render_curves=False)
            summary["mAOE_mod_pi"] = orientation_error_mod_pi(evaluator)
            return summary
    finally:
        if placeholder is not None:
            placeholder.unlink(missing_ok=True)
