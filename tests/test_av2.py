"""The synthetic world in AV2 format, read through av2's loaders and scored by av2's evaluate."""

import dataclasses
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from smv2d.data.av2 import (
    REQUIRED_LOG_FILES,
    RING_CAMERAS,
    AV2Dataset,
    detections_to_av2_dataframe,
    evaluate_av2,
    write_av2_detections,
)
from smv2d.data.classes import AV2_CLASS_NAMES
from smv2d.data.sample import Detections
from smv2d.data.synth.av2_writer import av2_uuid, log_id_for
from smv2d.data.synth.generate import frame_interval, generate, scene_splits
from smv2d.data.synth.world import WorldConfig, simulate_scene
from smv2d.errors import DataError
from smv2d.geometry import invert_se3, rot_z, transform_points, yaw_of

WORLD = WorldConfig(scenes=2, frames=4, image_size=(160, 96), objects_per_scene=14)
FULL_RANGE = (-160.0, -160.0, -10.0, 160.0, 160.0, 10.0)  # every annotation (<= 150 m) is a valid sample box


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return generate("av2", tmp_path_factory.mktemp("av2") / "world", WORLD, progress=False)


@pytest.fixture(scope="module")
def val(world):
    return AV2Dataset(world, "val", FULL_RANGE)


@pytest.fixture(scope="module")
def samples(val):
    return [val[i] for i in range(len(val))]


def _loader(world, split="val"):
    from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader

    return AV2SensorDataLoader(world / split, world / split)


def test_loads_through_av2s_loaders(world, tmp_path, monkeypatch):
    from av2.datasets.sensor import sensor_dataloader
    from av2.map.map_api import ArgoverseStaticMap
    from av2.structures.sweep import Sweep

    for split in ("train", "val"):
        loader = _loader(world, split)
        (log_id,) = loader.get_log_ids()
        timestamps = loader.get_ordered_log_lidar_timestamps(log_id)
        assert len(timestamps) == WORLD.frames and np.all(np.diff(timestamps) == 100_000_000)
        for ts in timestamps:
            loader.get_city_SE3_ego(log_id, ts)  # needs the exact timestamp in the pose file
            assert len(loader.get_labels_at_lidar_timestamp(log_id, ts)) > 0
            for cam in RING_CAMERAS:
                assert loader.get_closest_img_fpath(log_id, cam, ts).name == f"{ts}.jpg"
        front = loader.get_log_pinhole_camera(log_id, "ring_front_center")
        side = loader.get_log_pinhole_camera(log_id, "ring_side_left")
        assert (front.width_px, front.height_px) == (96, 160) and (side.width_px, side.height_px) == (160, 96)
        sweep = Sweep.from_feather(loader.get_lidar_fpath(log_id, timestamps[0]))
        assert len(sweep) > 1000 and sweep.laser_number.max() < 32
        assert loader.get_city_name(log_id) == "SYN"
        avm = ArgoverseStaticMap.from_map_dir(world / split / log_id / "map", build_raster=True)
        assert avm.raster_ground_height_layer is not None and avm.raster_roi_layer.array.any()

    # SensorDataloader writes its index under ~/.cache/av2 unless told not to (and creates the folder anyway)
    monkeypatch.setattr(sensor_dataloader, "HOME", tmp_path)
    loader = sensor_dataloader.SensorDataloader(world, with_annotations=True, with_cache=False)
    assert len(loader) == WORLD.scenes * WORLD.frames
    datum = loader[1]
    assert len(datum.annotations) > 0 and sorted(datum.synchronized_imagery) == sorted(RING_CAMERAS)
    assert datum.synchronized_imagery["ring_front_center"].img.shape == (160, 96, 3)


def test_every_annotation_is_inside_the_roi(world):
    from av2.evaluation.detection.utils import compute_objects_in_roi_mask
    from av2.map.map_api import ArgoverseStaticMap
    from av2.utils.io import read_city_SE3_ego, read_feather

    for log_dir in (world / "val").iterdir():
        avm = ArgoverseStaticMap.from_map_dir(log_dir / "map", build_raster=True)
        poses = read_city_SE3_ego(log_dir)
        annotations = read_feather(log_dir / "annotations.feather")
        for ts, rows in annotations.groupby("timestamp_ns"):
            boxes = rows[["tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz"]]
            boxes = boxes.to_numpy(np.float64)
            assert compute_objects_in_roi_mask(boxes, poses[ts], avm).all()
            far = boxes.copy()
            far[:, :2] += 500.0
            assert not compute_objects_in_roi_mask(far, poses[ts], avm).any()


def test_ground_truth_matches_av2_and_the_simulation(world, val, samples):
    loader = _loader(world)
    cfg = dataclasses.replace(WORLD, frame_interval=frame_interval("av2"))
    scene_index = scene_splits(cfg).index("val")
    scene = simulate_scene(cfg, scene_index)
    objects = {av2_uuid(cfg.seed, "av2_track", scene_index, o.index): o for o in scene.objects}
    assert val.scenes == [log_id_for(cfg.seed, scene_index)]
    for f, sample in enumerate(samples):
        log_id, ts = sample.current.token.split("/")
        assert sample.current.timestamp == pytest.approx(int(ts) / 1e9) and sample.index_in_scene == f
        assert (sample.previous is None) == (f == 0)
        cuboids = loader.get_labels_at_lidar_timestamp(log_id, int(ts)).cuboids
        gt = sample.gt
        assert len(cuboids) == len(gt) > 0
        for i, c in enumerate(cuboids):
            assert np.allclose(gt.centers[i], c.xyz_center_m, atol=1e-6)
            assert np.allclose(gt.sizes[i], [c.width_m, c.length_m, c.height_m], atol=1e-6)
            assert gt.yaws[i] == pytest.approx(yaw_of(c.dst_SE3_object.rotation), abs=1e-6)
            assert AV2_CLASS_NAMES[gt.labels[i]] == c.category
        # converted from the simulated world frame into the ego frame, velocities included
        world_to_ego = invert_se3(scene.ego_to_world[f])
        for i, track in enumerate(gt.instance_ids):
            obj = objects[track]
            assert np.allclose(gt.centers[i], transform_points(world_to_ego, obj.centers[f]), atol=1e-4)
            assert np.allclose(gt.sizes[i], obj.size_wlh, atol=1e-5)
            assert np.cos(gt.yaws[i] - yaw_of(world_to_ego[:3, :3] @ rot_z(obj.yaws[f]))) > 1 - 1e-9
            assert np.allclose(gt.velocities[i], world_to_ego[:2, :2] @ obj.velocities[f], atol=2e-3)
    moving = np.concatenate([np.hypot(*s.gt.velocities.T) for s in samples])
    assert (moving > 1.0).any() and (moving < 1e-3).any()


def test_boxes2d_agree_with_av2s_camera_model(world, samples):
    from av2.geometry.se3 import SE3
    from av2.structures.cuboid import Cuboid

    loader = _loader(world)
    compared = 0
    for sample in samples:
        log_id = sample.current.scene
        gt = sample.gt
        for view, boxes, index in zip(sample.current.cameras, gt.boxes2d, gt.boxes2d_index):
            camera = loader.get_log_pinhole_camera(log_id, view.name)
            assert np.allclose(view.K, camera.intrinsics.K) and view.image_size == (camera.width_px, camera.height_px)
            for box, i in zip(boxes, index):
                w, l, h = gt.sizes[i]
                cuboid = Cuboid(SE3(rot_z(gt.yaws[i]), gt.centers[i]), l, w, h, "", 0)
                uv, points_cam, _ = camera.project_ego_to_img(cuboid.vertices_m)
                if (points_cam[:, 2] <= 0.1).any():
                    continue  # partly behind the camera: our near-plane clipping differs from plain projection
                lo = np.clip(uv.min(axis=0), 0, [camera.width_px, camera.height_px])
                hi = np.clip(uv.max(axis=0), 0, [camera.width_px, camera.height_px])
                assert np.allclose(box, [*lo, *hi], atol=1.0), (view.name, box, lo, hi)
                compared += 1
    assert compared >= 10


def test_ground_truth_scores_perfectly_and_a_shift_shows_in_mate(world, samples, tmp_path):
    items = [(s.current, Detections.from_ground_truth(s.gt)) for s in samples]
    path = write_av2_detections(tmp_path / "detections.feather", detections_to_av2_dataframe(items))
    metrics, summary = evaluate_av2(path, world, "val", n_jobs=1)
    assert summary["mAP"] == 1.0 and summary["CDS"] >= 0.99, metrics
    assert set(summary["per_category_AP"].values()) == {1.0}
    assert "categories with a GT box" in summary["categories_source"] and len(summary["categories"]) >= 3

    shifted = [(f, dataclasses.replace(d, centers=d.centers + [0.3, 0.4, 0.0])) for f, d in items]
    _, summary = evaluate_av2(detections_to_av2_dataframe(shifted), world, "val", n_jobs=1)
    assert abs(summary["mATE"] - 0.5) <= 0.05 and summary["mAP"] < 1.0


def test_no_detections_at_all_score_zero(world, samples):
    _, summary = evaluate_av2(detections_to_av2_dataframe([]), world, "val", n_jobs=1)
    assert summary["mAP"] == 0.0 and summary["CDS"] == 0.0


def test_detections_dataframe_has_av2s_schema(samples):
    from av2.evaluation.detection.eval import DTS_COLUMNS

    df = detections_to_av2_dataframe([(samples[0].current, Detections.from_ground_truth(samples[0].gt))])
    assert set(DTS_COLUMNS) | {"log_id", "timestamp_ns", "category"} == set(df.columns)
    gt = samples[0].gt
    assert np.allclose(df[["length_m", "width_m", "height_m"]], gt.sizes[gt.valid][:, [1, 0, 2]], atol=1e-5)
    assert np.allclose(2 * np.arctan2(df["qz"], df["qw"]), gt.yaws[gt.valid], atol=1e-5)
    assert df["timestamp_ns"].dtype == np.int64 and len(detections_to_av2_dataframe([])) == 0


def test_frame_stride_takes_every_kth_sweep(world, val):
    strided = AV2Dataset(world, "val", FULL_RANGE, frame_stride=2)
    keys = [key for _, key in strided.entries]
    assert keys == [key for _, key in val.entries][::2]
    assert strided[1].previous.token == val[0].current.token
    # scored on its own sweeps only (by default every annotated sweep of the split counts)
    items = [(strided[i].current, Detections.from_ground_truth(strided[i].gt)) for i in range(len(strided))]
    _, summary = evaluate_av2(detections_to_av2_dataframe(items), world, "val", sweeps=keys)
    assert summary["mAP"] == 1.0 and summary["gt_sweeps"] == summary["detected_sweeps"] == len(keys)


def test_same_seed_gives_identical_files(world, tmp_path):
    again = generate("av2", tmp_path / "again", WORLD, progress=False)
    files = sorted(p.relative_to(world) for p in world.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert any(p.name == "annotations.feather" for p in files) and any(p.suffix == ".jpg" for p in files)
    for rel in files:
        assert (world / rel).read_bytes() == (again / rel).read_bytes(), rel


def _copy_val_log(world, tmp_path) -> tuple[Path, Path]:
    (log_dir,) = (world / "val").iterdir()
    copy = tmp_path / "broken" / "val" / log_dir.name
    shutil.copytree(log_dir, copy)
    return tmp_path / "broken", copy


def test_missing_dataroot_and_split(world, tmp_path):
    with pytest.raises(DataError, match=re.escape(str(tmp_path / "nope"))):
        AV2Dataset(tmp_path / "nope", "val")
    with pytest.raises(DataError, match=re.escape(str(world / "test"))) as e:
        AV2Dataset(world, "test")
    assert "train, val" in str(e.value)


@pytest.mark.parametrize("name", REQUIRED_LOG_FILES)
def test_a_log_missing_a_required_file(world, tmp_path, name):
    root, log_dir = _copy_val_log(world, tmp_path)
    (log_dir / name).unlink()
    with pytest.raises(DataError, match=re.escape(str(log_dir / name))):
        AV2Dataset(root, "val")


def test_camera_only_logs_load(world, val, tmp_path):
    root, log_dir = _copy_val_log(world, tmp_path)
    shutil.rmtree(log_dir / "sensors" / "lidar")
    sample = AV2Dataset(root, "val", FULL_RANGE)[1]
    assert sample.current.token == val[1].current.token and len(sample.current.cameras) == 7
    assert np.array_equal(sample.gt.centers, val[1].gt.centers)


def test_a_missing_image(world, tmp_path):
    root, log_dir = _copy_val_log(world, tmp_path)
    folder = log_dir / "sensors" / "cameras" / "ring_side_left"
    sorted(folder.glob("*.jpg"))[1].unlink()
    dataset = AV2Dataset(root, "val")
    dataset[0]
    with pytest.raises(DataError, match=re.escape(str(folder))):
        dataset[1]
