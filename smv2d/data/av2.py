"""Argoverse 2 sensor-dataset data (real AV2 or the synthetic world) through av2's ``AV2SensorDataLoader``;
detections back out as av2's detection DataFrame / feather, scored by av2's own ``evaluate``.

AV2 stores boxes in the ego frame at the lidar timestamp with sizes (length, width, height); the sample
contract uses (w, l, h): the conversion happens here, on the way in and on the way out."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pandas as pd

from smv2d.data.base import DEFAULT_RANGE, SceneDataset
from smv2d.data.classes import AV2_CLASS_INDEX, AV2_CLASS_NAMES
from smv2d.data.sample import CameraView, Detections, Frame, GroundTruth
from smv2d.errors import DataError
from smv2d.geometry import invert_se3

RING_CAMERAS = (
    "ring_front_center",
    "ring_front_left",
    "ring_front_right",
    "ring_side_left",
    "ring_side_right",
    "ring_rear_left",
    "ring_rear_right",
)
REQUIRED_LOG_FILES = (
    "annotations.feather",
    "city_SE3_egovehicle.feather",
    "calibration/egovehicle_SE3_sensor.feather",
    "calibration/intrinsics.feather",
)
CUBOID_COLUMNS = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")
DETECTION_DTYPES = {
    **{c: np.float32 for c in CUBOID_COLUMNS},
    "score": np.float32,
    "log_id": str,
    "timestamp_ns": np.int64,
    "category": str,
}


def write_feather(df: pd.DataFrame, path: str | Path) -> None:
    """A feather file as AV2's are: no index, plain utf8 strings (pandas 3 would write large_string)."""
    import pyarrow as pa
    from pyarrow import feather

    table = pa.Table.from_pandas(df, preserve_index=False)
    fields = [f.with_type(pa.string()) if pa.types.is_large_string(f.type) else f for f in table.schema]
    feather.write_feather(table.cast(pa.schema(fields, metadata=table.schema.metadata)), str(path))


def split_dir(dataroot: str | Path, split: str) -> Path:
    root = Path(dataroot)
    if not root.is_dir():
        raise DataError(f"{root}: AV2 dataroot does not exist")
    folder = root / split
    if not folder.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
        raise DataError(f"{folder}: split folder not found (splits here: {', '.join(found) or 'none'})")
    return folder


def check_log(log_dir: Path) -> None:
    for name in REQUIRED_LOG_FILES:
        if not (log_dir / name).is_file():
            raise DataError(f"{log_dir / name}: required AV2 file missing (log {log_dir.name})")


NOT_EVALUATED = ("ANIMAL", "OFFICIAL_SIGNALER", "RAILED_VEHICLE", "TRAFFIC_LIGHT_TRAILER")
"""AV2's annotation categories outside its 26 evaluation categories (``AV2_CLASS_NAMES``): read from the annotations,
neither trained on nor scored (av2's own evaluation leaves them out too); counted and named in the eval output."""
ANNOTATION_CATEGORIES = tuple(sorted((*AV2_CLASS_NAMES, *NOT_EVALUATED)))
"""The 30 categories of AV2's sensor-dataset annotations (av2.datasets.sensor.constants.AnnotationCategories)."""
SIZE_COLUMNS = ("length_m", "width_m", "height_m")


def check_cuboids(df: pd.DataFrame, path: Path, categories: Sequence[str], extra: Sequence[str] = ()) -> None:
    """One line naming the file, the row, the column and its value where a cuboid table (annotations.feather or a
    detections feather) has a missing column, a value that is not a finite number, a size <= 0, a zero quaternion or
    a category outside ``categories``; before anything reads it."""
    needed = (*CUBOID_COLUMNS, *extra, "category")
    missing = [c for c in needed if c not in df.columns]
    if missing:
        raise DataError(
            f"{path}: lacks the av2 column(s) {', '.join(missing)} (an av2 cuboid table has {', '.join(needed)})"
        )
    if df.empty:  # no boxes (e.g. a detector that found nothing): nothing to check
        return
    for column in (*CUBOID_COLUMNS, *(c for c in extra if c in ("score", "num_interior_pts"))):
        values = df[column]
        if not pd.api.types.is_numeric_dtype(values) or pd.api.types.is_bool_dtype(values):
            first = next((v for v in values if not isinstance(v, (int, float)) or isinstance(v, bool)), values.iloc[0])
            raise DataError(f"{path}: column {column} holds {values.dtype} values (e.g. {first!r}), not numbers")
        bad = ~np.isfinite(values.to_numpy(np.float64))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"{path}: row {i} has {column} = {values.iloc[i]}; every coordinate, size, rotation and score must "
                f"be a finite number ({int(bad.sum())} row(s) are not)"
            )
    sizes = df[list(SIZE_COLUMNS)].to_numpy(np.float64)
    if (sizes <= 0).any():
        i, j = (int(k[0]) for k in np.nonzero(sizes <= 0))
        raise DataError(f"{path}: row {i} has {SIZE_COLUMNS[j]} = {sizes[i, j]}; sizes are in metres and must be > 0")
    quats = df[["qw", "qx", "qy", "qz"]].to_numpy(np.float64)
    zero = np.linalg.norm(quats, axis=1) == 0
    if zero.any():
        i = int(np.flatnonzero(zero)[0])
        raise DataError(f"{path}: row {i} has the quaternion qw, qx, qy, qz = 0, 0, 0, 0; expected a unit quaternion")
    unknown = ~df["category"].isin(categories)
    if unknown.any():
        i = int(np.flatnonzero(unknown.to_numpy())[0])
        raise DataError(
            f"{path}: row {i} has category {df['category'].iloc[i]!r}, not one of the {len(categories)} "
            f"{'AV2 evaluation' if len(categories) == len(AV2_CLASS_NAMES) else 'AV2 annotation'} categories; "
            f"valid: {', '.join(categories)}"
        )


def check_av2_detections(path: str | Path, source: "AV2Dataset") -> None:
    """A detections feather to score on ``source`` (its split), checked before the evaluator reads it: av2's columns,
    finite values, positive sizes, one of the 26 evaluation categories, and every (log_id, timestamp_ns) an annotated
    sweep of the split; one line naming the file, row and value otherwise."""
    from pyarrow import feather

    path = Path(path)
    try:
        df = feather.read_table(str(path)).to_pandas()
    except Exception as e:  # pyarrow: ArrowInvalid, OSError ... for a file that is no feather
        raise DataError(f"{path}: not a readable feather file ({type(e).__name__}: {e})") from None
    check_cuboids(df, path, AV2_CLASS_NAMES, extra=("score", "log_id", "timestamp_ns"))
    logs = source._logs
    unknown = ~df["log_id"].astype(str).isin(list(logs))
    if unknown.any():
        i = int(np.flatnonzero(unknown.to_numpy())[0])
        raise DataError(
            f"{path}: row {i} names log_id {df['log_id'].iloc[i]!r}, which split {source.split!r} of "
            f"{source.dataroot} does not have ({int(unknown.sum())} row(s); its logs: {', '.join(sorted(logs)[:5])}"
            f"{', ...' if len(logs) > 5 else ''})"
        )
    if len(df) and not pd.api.types.is_integer_dtype(df["timestamp_ns"]):
        raise DataError(f"{path}: column timestamp_ns holds {df['timestamp_ns'].dtype} values, not integers (ns)")
    annotated = pd.MultiIndex.from_tuples(
        [(log_id, t) for log_id, log in logs.items() for t in log.rows], names=["log_id", "timestamp_ns"]
    )
    swept = pd.MultiIndex.from_arrays([df["log_id"].astype(str), df["timestamp_ns"].astype(np.int64)]).isin(annotated)
    if not swept.all():
        i = int(np.flatnonzero(~swept)[0])
        raise DataError(
            f"{path}: row {i} has timestamp_ns {int(df['timestamp_ns'].iloc[i])}, not an annotated sweep of log "
            f"{df['log_id'].iloc[i]!r} ({int((~swept).sum())} row(s); detections are at the lidar timestamps of "
            "annotations.feather)"
        )


def track_velocities(annotations: pd.DataFrame, poses: dict[int, np.ndarray]) -> np.ndarray:
    """(N, 2) velocity of every annotation in its own ego frame: central differences of the track's
    neighbouring annotations in the city frame (one-sided at a track's ends, 0 for a single annotation)."""
    ts = annotations["timestamp_ns"].to_numpy()
    T = np.stack([poses[int(t)] for t in ts]) if len(ts) else np.zeros((0, 4, 4))
    xyz = annotations[["tx_m", "ty_m", "tz_m"]].to_numpy(np.float64)
    city = np.einsum("nij,nj->ni", T[:, :3, :3], xyz) + T[:, :3, 3]
    t = (ts - ts.min()) * 1e-9 if len(ts) else np.zeros(0)  # seconds since the log's start: exact in float64
    track = pd.DataFrame(
        {"track": annotations["track_uuid"].to_numpy(), "t": t, "x": city[:, 0], "y": city[:, 1], "z": city[:, 2]}
    ).sort_values(["track", "t"])
    cols = ["t", "x", "y", "z"]
    grouped = track.groupby("track", sort=False)[cols]
    prev = grouped.shift(1).fillna(track[cols])
    nxt = grouped.shift(-1).fillna(track[cols])
    dt = (nxt["t"] - prev["t"]).to_numpy()
    delta = (nxt[["x", "y", "z"]] - prev[["x", "y", "z"]]).to_numpy()
    v_sorted = np.divide(delta, dt[:, None], out=np.zeros_like(delta), where=dt[:, None] > 0)
    v_city = np.empty_like(v_sorted)
    v_city[track.index.to_numpy()] = v_sorted
    return np.einsum("nji,nj->ni", T[:, :3, :3], v_city)[:, :2]  # R^T v: city -> ego


@dataclass
class _Log:
    annotations: pd.DataFrame  # annotations.feather plus vx_ego, vy_ego
    poses: dict[int, np.ndarray]  # timestamp_ns -> city_SE3_egovehicle (4x4)
    rows: dict[int, np.ndarray]  # lidar timestamp_ns -> row positions in ``annotations``
    cameras: dict[str, Any] = field(default_factory=dict)  # camera name -> av2 PinholeCamera

    @property
    def timestamps(self) -> list[int]:
        return sorted(self.rows)


def load_log(log_dir: Path) -> _Log:
    from av2.utils.io import read_city_SE3_ego, read_feather

    annotations = read_feather(log_dir / "annotations.feather")
    check_cuboids(
        annotations,
        log_dir / "annotations.feather",
        ANNOTATION_CATEGORIES,
        extra=("timestamp_ns", "track_uuid", "num_interior_pts"),
    )
    poses = {int(t): pose.transform_matrix for t, pose in read_city_SE3_ego(log_dir).items()}
    missing = sorted(set(annotations["timestamp_ns"].astype(int)) - poses.keys())
    if missing:
        raise DataError(f"{log_dir / 'city_SE3_egovehicle.feather'}: no ego pose at annotated timestamp {missing[0]}")
    velocities = track_velocities(annotations, poses)
    annotations = annotations.assign(vx_ego=velocities[:, 0], vy_ego=velocities[:, 1])
    rows = {int(t): idx for t, idx in annotations.groupby("timestamp_ns").indices.items()}
    return _Log(annotations, poses, rows)


class AV2Dataset(SceneDataset):
    """Annotated sweeps of an AV2 split in log and time order. The ego frame of a sample is the ego pose at
    its lidar timestamp; each camera gives the image nearest that timestamp. ``frame_stride`` keeps every
    k-th sweep of a log, so the previous frame of a sample is k sweeps (k / 10 s) back. Labels index the 26
    evaluated AV2 categories (``AV2_CLASS_NAMES``); annotations of other categories are not read."""

    format = "av2"

    def __init__(
        self,
        dataroot: str | Path,
        split: str,
        point_cloud_range: Sequence[float] = DEFAULT_RANGE,
        frame_stride: int = 1,
    ):
        from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader

        if frame_stride < 1:
            raise DataError(f"frame_stride = {frame_stride}: must be >= 1")
        self.split, self.frame_stride = split, frame_stride
        self.split_dir = split_dir(dataroot, split)
        self.loader = AV2SensorDataLoader(data_dir=self.split_dir, labels_dir=self.split_dir)
        self._logs: dict[str, _Log] = {}
        entries = []
        for log_id in self.loader.get_log_ids():
            check_log(self.split_dir / log_id)
            self._logs[log_id] = load_log(self.split_dir / log_id)
            entries += [(log_id, (log_id, t)) for t in self._logs[log_id].timestamps[::frame_stride]]
        if not entries:
            raise DataError(f"{self.split_dir}: no annotated AV2 logs in this split")
        categories = pd.concat([log.annotations["category"] for log in self._logs.values()])
        counts = categories[categories.isin(NOT_EVALUATED)].value_counts()
        self.not_evaluated: dict[str, int] = {str(c): int(n) for c, n in sorted(counts.items())}
        """Boxes per annotation category outside the 26 evaluation ones (``NOT_EVALUATED``) in the split: not read."""
        super().__init__(dataroot, entries, point_cloud_range)

    def _pinhole(self, log_id: str, name: str):
        log = self._logs[log_id]
        if name not in log.cameras:
            try:
                log.cameras[name] = self.loader.get_log_pinhole_camera(log_id, name)
            except KeyError:
                path = self.split_dir / log_id / "calibration"
                raise DataError(f"{path}: no calibration for camera {name}") from None
        return log.cameras[name]

    def _camera(self, log_id: str, name: str, ts: int, global_to_ego: np.ndarray) -> CameraView:
        path = self.loader.get_closest_img_fpath(log_id, name, ts)
        if path is None or not path.is_file():
            folder = self.split_dir / log_id / "sensors" / "cameras" / name
            raise DataError(f"{folder}: no image within half a camera frame of lidar timestamp {ts}")
        cam = self._pinhole(log_id, name)
        cam_to_ego = cam.ego_SE3_cam.transform_matrix
        cam_pose = self._logs[log_id].poses.get(int(path.stem))
        if cam_pose is not None:  # the image can be a few ms off the sweep: express it in the sweep's ego frame
            cam_to_ego = global_to_ego @ cam_pose @ cam_to_ego
        return CameraView(name, str(path), cam.intrinsics.K.copy(), cam_to_ego, (cam.width_px, cam.height_px))

    def frame(self, key: tuple[str, int]) -> Frame:
        log_id, ts = key
        ego_to_global = self._logs[log_id].poses[ts]
        global_to_ego = invert_se3(ego_to_global)
        cameras = [self._camera(log_id, name, ts, global_to_ego) for name in RING_CAMERAS]
        return Frame(f"{log_id}/{ts}", log_id, ts / 1e9, ego_to_global, cameras)

    def ground_truth(self, key: tuple[str, int], frame: Frame) -> GroundTruth:
        from av2.geometry.geometry import quat_to_mat

        log_id, ts = key
        rows = self._logs[log_id].annotations.iloc[self._logs[log_id].rows[ts]]
        rows = rows[rows["category"].isin(AV2_CLASS_NAMES)]  # the 26 evaluated categories
        if rows.empty:
            return GroundTruth.empty()
        R = quat_to_mat(rows[["qw", "qx", "qy", "qz"]].to_numpy(np.float64))
        return GroundTruth(
            centers=rows[["tx_m", "ty_m", "tz_m"]].to_numpy(np.float64),
            sizes=rows[["width_m", "length_m", "height_m"]].to_numpy(np.float64),
            yaws=np.arctan2(R[:, 1, 0], R[:, 0, 0]),
            velocities=rows[["vx_ego", "vy_ego"]].to_numpy(np.float64),
            labels=rows["category"].map(AV2_CLASS_INDEX).to_numpy(np.int64),
            valid=rows["num_interior_pts"].to_numpy() > 0,
            instance_ids=rows["track_uuid"].astype(str).tolist(),
        )


def _sweep_of(frame: Frame) -> tuple[str, int]:
    log_id, _, ts = frame.token.rpartition("/")
    if not log_id or not ts.isdigit():
        raise DataError(f"frame token {frame.token!r} is not '<log_id>/<lidar timestamp_ns>' (not an AV2 frame)")
    return log_id, int(ts)


def detections_to_av2_dataframe(items: Sequence[tuple[Frame, Detections]]) -> pd.DataFrame:
    """av2's detection table: ego frame at the lidar timestamp, length/width/height, wxyz quaternion of the yaw."""
    tables = []
    for frame, det in items:
        log_id, ts = _sweep_of(frame)
        half_yaw = np.asarray(det.yaws, dtype=np.float64) / 2
        tables.append(
            pd.DataFrame(
                {
                    "tx_m": det.centers[:, 0],
                    "ty_m": det.centers[:, 1],
                    "tz_m": det.centers[:, 2],
                    "length_m": det.sizes[:, 1],
                    "width_m": det.sizes[:, 0],
                    "height_m": det.sizes[:, 2],
                    "qw": np.cos(half_yaw),
                    "qx": 0.0,
                    "qy": 0.0,
                    "qz": np.sin(half_yaw),
                    "score": det.scores,
                    "log_id": log_id,
                    "timestamp_ns": ts,
                    "category": [AV2_CLASS_NAMES[int(label)] for label in det.labels],
                },
                columns=list(DETECTION_DTYPES),
            )
        )
    if not tables:
        return pd.DataFrame({c: pd.Series(dtype=t) for c, t in DETECTION_DTYPES.items()})
    return pd.concat(tables, ignore_index=True).astype(DETECTION_DTYPES)


def write_av2_detections(path: str | Path, df: pd.DataFrame) -> Path:
    from smv2d.utils.io import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        write_feather(df, tmp)
    return path


def _evaluated_categories(gts: pd.DataFrame, max_range: float, competition: tuple[str, ...]) -> tuple[str, ...]:
    """Categories with at least one box av2 scores (lidar points inside, centre within range), in av2's order."""
    distance = np.linalg.norm(gts[["tx_m", "ty_m", "tz_m"]].to_numpy(np.float64), axis=1)
    present = set(gts.loc[(gts["num_interior_pts"] > 0) & (distance < max_range), "category"])
    return tuple(c for c in competition if c in present)


def check_maps(split_folder: Path, log_ids: Iterable[str]) -> None:
    for log_id in log_ids:
        if not any((split_folder / log_id / "map").glob("log_map_archive_*.json")):
            raise DataError(
                f"{split_folder / log_id / 'map'}: no vector map (log_map_archive_*.json); "
                "av2's ROI filter needs one per log"
            )


def evaluate_av2(
    dts: pd.DataFrame | str | Path,
    dataroot: str | Path,
    split: str,
    categories: Sequence[str] | None = None,
    max_range: float = 150.0,
    n_jobs: int = 1,
    *,
    sweeps: Iterable[tuple[str, int]] | None = None,
) -> tuple[pd.DataFrame, dict]:
    """Score detections (a DataFrame or a feather path) with ``av2.evaluation.detection.eval.evaluate``
    against the split's annotations, ROI filter on. ``categories=None`` evaluates the categories that have a
    scorable GT box (the default 26 would give AP 0 to every absent one). ``sweeps`` restricts the GT to
    some (log_id, timestamp_ns) sweeps, e.g. a strided dataset's keys; by default every annotated sweep counts."""
    from av2.evaluation.detection.eval import evaluate
    from av2.evaluation.detection.utils import DetectionCfg
    from av2.utils.io import read_all_annotations, read_feather

    folder = split_dir(dataroot, split)
    if not isinstance(dts, pd.DataFrame):
        dts = read_feather(Path(dts))
    missing = [c for c in DETECTION_DTYPES if c not in dts.columns]
    if missing:
        raise DataError(f"detections lack av2 column(s) {', '.join(missing)}")
    if not any(folder.glob("*/annotations.feather")):
        raise DataError(f"{folder}: no annotations.feather in any log of this split")
    gts = read_all_annotations(Path(dataroot), split)
    if sweeps is not None:
        keep = pd.MultiIndex.from_tuples(list(sweeps), names=["log_id", "timestamp_ns"])
        gts = gts[pd.MultiIndex.from_frame(gts[["log_id", "timestamp_ns"]]).isin(keep)]
        dts = dts[pd.MultiIndex.from_frame(dts[["log_id", "timestamp_ns"]]).isin(keep)]
    unknown = sorted(set(dts["log_id"]) - set(gts["log_id"]))
    if unknown:
        raise DataError(f"{folder}: detections name log(s) without annotations here: {', '.join(unknown[:3])}")
    check_maps(folder, gts["log_id"].unique())

    competition = DetectionCfg().categories
    if categories is None:
        categories = _evaluated_categories(gts, max_range, competition)
        source = f"the {len(categories)} categories with a GT box that has lidar points within {max_range:g} m"
    else:
        categories = tuple(categories)
        bad = [c for c in categories if c not in competition]
        if bad:
            raise DataError(f"unknown AV2 categor(ies) {', '.join(bad)}; valid: {', '.join(competition)}")
        source = "given"
    if not categories:
        raise DataError(f"{folder}: no GT box with lidar points within {max_range:g} m: nothing to evaluate")
    cfg = DetectionCfg(categories=categories, dataset_dir=folder, max_range_m=max_range)
    _, _, metrics = evaluate(dts.reset_index(drop=True), gts.reset_index(drop=True), cfg, n_jobs=n_jobs)
    mean = metrics.loc["AVERAGE_METRICS"]
    summary = {
        "mAP": float(mean["AP"]),
        "CDS": float(mean["CDS"]),
        "mATE": float(mean["ATE"]),
        "mASE": float(mean["ASE"]),
        "mAOE": float(mean["AOE"]),
        "per_category_AP": {c: float(metrics.loc[c, "AP"]) for c in categories},
        "categories": list(categories),
        "categories_source": source,
        "max_range_m": max_range,
        "gt_sweeps": int(gts.groupby(["log_id", "timestamp_ns"]).ngroups),
        "detected_sweeps": int(dts.groupby(["log_id", "timestamp_ns"]).ngroups) if len(dts) else 0,
    }
    return metrics, summary
