"""The synthetic world in nuScenes format, read through the devkit and scored by its DetectionEval."""

import dataclasses
import hashlib
import json
import shutil

import numpy as np
import pytest
from pyquaternion import Quaternion

from smv2d.data.classes import CLASS_NAMES
from smv2d.data.nuscenes_dataset import (
    NuScenesDataset,
    detections_to_nuscenes,
    evaluate_nuscenes,
    open_nuscenes,
    write_nuscenes_results,
)
from smv2d.data.sample import Detections
from smv2d.data.synth.generate import MANIFEST, generate
from smv2d.data.synth.nuscenes_writer import TABLES, VERSION
from smv2d.data.synth.world import WorldConfig
from smv2d.errors import DataError
from smv2d.geometry import se3_from_quat, yaw_of


@pytest.fixture(scope="module")
def val(nuscenes_world):
    return NuScenesDataset(nuscenes_world, VERSION, "synth_val")


def test_loads_with_the_devkit(nuscenes_world):
    nusc = open_nuscenes(nuscenes_world, VERSION)
    assert len(nusc.scene) == 3 and len(nusc.sample) == 12
    assert {s["channel"] for s in nusc.sensor} == {
        "CAM_FRONT",
        "CAM_FRONT_RIGHT",
        "CAM_FRONT_LEFT",
        "CAM_BACK",
        "CAM_BACK_LEFT",
        "CAM_BACK_RIGHT",
        "LIDAR_TOP",
    }
    for table in TABLES:
        assert getattr(nusc, table), f"table {table} is empty"
    sample = nusc.sample[5]
    assert len(sample["data"]) == 7 and sample["anns"]
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    points = np.fromfile(nuscenes_world / lidar["filename"], dtype=np.float32).reshape(-1, 5)
    assert len(points) > 1000
    splits = json.loads((nuscenes_world / VERSION / "splits.json").read_text())
    assert sorted(splits) == ["synth_train", "synth_val"] and len(splits["synth_val"]) == 2


def test_annotations_are_consistent_with_motion_and_visibility(nuscenes_world):
    nusc = open_nuscenes(nuscenes_world, VERSION)
    attributes = {a["token"]: a["name"] for a in nusc.attribute}
    seen_moving = seen_static = 0
    for ann in nusc.sample_annotation:
        v = nusc.box_velocity(ann["token"])
        speed = np.hypot(v[0], v[1]) if not np.isnan(v[0]) else None
        names = [attributes[t] for t in ann["attribute_tokens"]]
        if speed is not None and names:
            moving = names[0] in ("vehicle.moving", "cycle.with_rider", "pedestrian.moving")
            assert moving == (speed > 0.2), (names, speed)
            seen_moving += moving
            seen_static += not moving
        if ann["num_lidar_pts"] == 0:
            assert ann["visibility_token"] in "1234"
    assert seen_moving > 0 and seen_static > 0
    assert any(a["num_lidar_pts"] == 0 for a in nusc.sample_annotation), "some boxes are occluded or far"
    assert any(a["num_lidar_pts"] > 0 for a in nusc.sample_annotation)


def test_every_class_observed_in_val(val):
    present = set()
    for i in range(len(val)):
        gt = val[i].gt
        present |= {CLASS_NAMES[label] for label, ok in zip(gt.labels, gt.valid) if ok}
    assert present == set(CLASS_NAMES)


def _evaluate(val, items, out):
    path = write_nuscenes_results(out / "results_nusc.json", detections_to_nuscenes(items))
    return evaluate_nuscenes(path, val.nusc, "synth_val", out / "eval")


def test_ground_truth_scores_perfectly_and_a_shift_shows_in_mate(val, tmp_path):
    items = [(val[i].current, Detections.from_ground_truth(val[i].gt)) for i in range(len(val))]
    perfect = _evaluate(val, items, tmp_path / "perfect")
    assert perfect["mean_ap"] == pytest.approx(1.0)
    assert perfect["nd_score"] >= 0.99
    assert (tmp_path / "perfect" / "eval" / "metrics_summary.json").is_file()
    shifted = [(f, dataclasses.replace(d, centers=d.centers + np.array([0.5, 0.0, 0.0]))) for f, d in items]
    metrics = _evaluate(val, shifted, tmp_path / "shifted")
    assert abs(metrics["tp_errors"]["trans_err"] - 0.5) <= 0.05
    assert perfect["mAOE_mod_pi"] == pytest.approx(0.0, abs=1e-3)
    turned = [(f, dataclasses.replace(d, yaws=d.yaws + np.pi)) for f, d in items]  # every box facing backwards
    metrics = _evaluate(val, turned, tmp_path / "turned")
    # the devkit's mAOE: pi for the 8 classes scored modulo 2 pi, 0 for barriers (modulo pi): 8 / 9 x pi
    assert metrics["tp_errors"]["orient_err"] == pytest.approx(8 / 9 * np.pi, abs=0.02)
    assert metrics["mAOE_mod_pi"] == pytest.approx(0.0, abs=1e-3)  # ours: the axis is right


def test_split_half_noise_is_zero_for_perfect_results_and_not_for_half_right_ones(val, tmp_path):
    """Ours (smv2d/engine/val_noise.py): the spread of the devkit's scores over random halves of the split."""
    from smv2d.engine.val_noise import split_half_noise

    items = [(val[i].current, Detections.from_ground_truth(val[i].gt)) for i in range(len(val))]
    perfect = write_nuscenes_results(tmp_path / "perfect.json", detections_to_nuscenes(items))
    noise = split_half_noise(perfect, val.nusc, "synth_val", rounds=4)
    assert noise["samples"] == len(val) and noise["mAP"] == pytest.approx(1.0)
    assert noise["split std mAP"] == pytest.approx(0.0, abs=1e-9)
    # every other sample's boxes 3 m off: which samples a half holds now moves its score
    shifted = [
        (f, dataclasses.replace(d, centers=d.centers + np.array([3.0, 0.0, 0.0])) if i % 2 else d)
        for i, (f, d) in enumerate(items)
    ]
    half_right = write_nuscenes_results(tmp_path / "half.json", detections_to_nuscenes(shifted))
    noise = split_half_noise(half_right, val.nusc, "synth_val", rounds=4)
    assert 0.2 < noise["mAP"] < 0.9 and noise["split std mAP"] > 0.01
    with pytest.raises(ValueError, match="at least 2 halves"):
        split_half_noise(perfect, val.nusc, "synth_val", rounds=1)


def test_no_detections_at_all_score_zero_instead_of_crashing_the_devkit(val, tmp_path):
    empty = Detections.from_ground_truth(val[0].gt)
    empty = dataclasses.replace(empty, **{f.name: getattr(empty, f.name)[:0] for f in dataclasses.fields(empty)})
    metrics = _evaluate(val, [(val[i].current, empty) for i in range(len(val))], tmp_path)
    assert metrics["mean_ap"] == 0.0 and metrics["nd_score"] == 0.0
    assert set(metrics["tp_errors"].values()) == {1.0}
    assert not any(json.loads((tmp_path / "results_nusc.json").read_text())["results"].values())
    assert sorted(p.name for p in (tmp_path / "eval").iterdir() if p.name.startswith(".")) == []


def test_results_file_follows_the_devkit_format(val):
    items = [(val[i].current, Detections.from_ground_truth(val[i].gt)) for i in range(len(val))]
    results = detections_to_nuscenes(items)
    assert set(results["results"]) == {val.entries[i][1] for i in range(len(val))}
    box = next(b for boxes in results["results"].values() for b in boxes)
    assert type(box["detection_score"]) is float and len(box["rotation"]) == 4 and len(box["velocity"]) == 2
    assert abs(np.linalg.norm(box["rotation"]) - 1) < 1e-9 and box["detection_name"] in CLASS_NAMES


def test_adapter_gt_matches_the_devkit_boxes(val):
    nusc = val.nusc
    for i in range(len(val)):
        sample = val[i]
        lidar_token = nusc.get("sample", sample.current.token)["data"]["LIDAR_TOP"]
        sd = nusc.get("sample_data", lidar_token)
        calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        lidar_to_ego = se3_from_quat(calib["rotation"], calib["translation"])
        _, boxes, _ = nusc.get_sample_data(lidar_token)
        by_instance = {nusc.get("sample_annotation", b.token)["instance_token"]: b for b in boxes}
        assert len(by_instance) == len(sample.gt)
        for j, inst in enumerate(sample.gt.instance_ids):
            b = by_instance[inst]
            T = lidar_to_ego @ se3_from_quat(b.orientation.elements, b.center)
            np.testing.assert_allclose(sample.gt.centers[j], T[:3, 3], atol=1e-6)
            np.testing.assert_allclose(sample.gt.sizes[j], b.wlh, atol=1e-9)
            assert abs(np.angle(np.exp(1j * (sample.gt.yaws[j] - yaw_of(T[:3, :3]))))) < 1e-6
            v_global = np.nan_to_num(nusc.box_velocity(b.token))[:2]
            R = sample.current.ego_to_global[:2, :2]
            np.testing.assert_allclose(sample.gt.velocities[j], R.T @ v_global, atol=1e-6)


def test_projected_2d_boxes_agree_with_view_points(val):
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

    nusc = val.nusc
    compared = 0
    for i in range(len(val)):
        sample = val[i]
        record = nusc.get("sample", sample.current.token)
        for cam, boxes2d, index in zip(sample.current.cameras, sample.gt.boxes2d, sample.gt.boxes2d_index):
            _, boxes, K = nusc.get_sample_data(record["data"][cam.name], box_vis_level=BoxVisibility.NONE)
            by_instance = {nusc.get("sample_annotation", b.token)["instance_token"]: b for b in boxes}
            for box2d, j in zip(boxes2d, index):
                b = by_instance[sample.gt.instance_ids[j]]
                corners = b.corners()
                if corners[2].min() <= 0.1:
                    continue
                uv = view_points(corners, K, normalize=True)[:2]
                ref = np.array([uv[0].min(), uv[1].min(), uv[0].max(), uv[1].max()])
                w, h = cam.image_size
                if ref[0] < 0 or ref[1] < 0 or ref[2] > w or ref[3] > h:
                    continue  # ours is clipped to the image
                np.testing.assert_allclose(box2d, ref, atol=1.0)
                compared += 1
    assert compared >= 10


def test_same_seed_gives_byte_identical_output(tmp_path):
    cfg = WorldConfig(scenes=2, frames=2, image_size=(96, 64), objects_per_scene=10, seed=3)

    def digest(root):
        files = sorted(p for p in root.rglob("*") if p.is_file())
        return {str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest() for p in files}

    a = digest(generate("nuscenes", tmp_path / "a", cfg, progress=False))
    b = digest(generate("nuscenes", tmp_path / "b", cfg, progress=False))
    assert a == b and any(k.endswith(".jpg") for k in a)
    c = digest(generate("nuscenes", tmp_path / "c", dataclasses.replace(cfg, seed=4), progress=False))
    assert c["v1.0-synth/sample_annotation.json"] != a["v1.0-synth/sample_annotation.json"]


def test_a_crash_leaves_no_dataset(tmp_path, monkeypatch):
    from smv2d.data.synth import nuscenes_writer

    calls = {"n": 0}
    original = nuscenes_writer.NuScenesWriter.write_frame

    def crash(self, *args):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("simulated crash")
        return original(self, *args)

    monkeypatch.setattr(nuscenes_writer.NuScenesWriter, "write_frame", crash)
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate(
            "nuscenes",
            tmp_path / "w",
            WorldConfig(scenes=2, frames=2, image_size=(64, 64), objects_per_scene=10),
            progress=False,
        )
    assert list(tmp_path.iterdir()) == []


def test_bad_input_errors_name_the_path(nuscenes_world, tmp_path):
    with pytest.raises(DataError, match="/nonexistent/root: nuScenes dataroot does not exist"):
        NuScenesDataset("/nonexistent/root", VERSION, "synth_val")
    with pytest.raises(DataError, match="version folder not found.*versions here: v1.0-synth"):
        NuScenesDataset(nuscenes_world, "v1.0-mini", "mini_val")
    with pytest.raises(DataError, match="unknown split 'nope'.*synth_train, synth_val"):
        NuScenesDataset(nuscenes_world, VERSION, "nope")
    broken = tmp_path / "broken"
    shutil.copytree(nuscenes_world, broken)
    (broken / VERSION / "sample.json").unlink()
    with pytest.raises(DataError, match=r"broken/v1.0-synth/sample.json: nuScenes table missing"):
        NuScenesDataset(broken, VERSION, "synth_val")


def test_missing_and_unreadable_images(nuscenes_world, tmp_path):
    from smv2d.data.loader import load_image

    copy = tmp_path / "copy"
    shutil.copytree(nuscenes_world, copy)
    ds = NuScenesDataset(copy, VERSION, "synth_val")
    missing = ds[0].current.cameras[0].image_path
    bad = ds[3].current.cameras[1].image_path
    __import__("os").remove(missing)
    with pytest.raises(DataError, match="image missing"):
        ds[0]
    with open(bad, "wb") as f:
        f.write(b"not a jpeg")
    with pytest.raises(DataError, match="image unreadable"):
        load_image(bad)


def test_scene_starts_and_single_sample_scenes_have_no_previous_frame(val):
    assert val[0].previous is None and val[0].is_scene_start
    assert val[1].previous.token == val.entries[0][1] and val[1].index_in_scene == 1
    start_of_second = val.scene_indices()[val.scenes[1]][0]
    assert val[start_of_second].previous is None

    from smv2d.data.base import SceneDataset
    from smv2d.data.sample import Frame, GroundTruth

    class Toy(SceneDataset):
        def frame(self, key):
            return Frame(str(key), "s", 0.0, np.eye(4), [])

        def ground_truth(self, key, frame):
            return GroundTruth.empty()

    toy = Toy("/toy", [("lonely", 0), ("pair", 1), ("pair", 2)])
    assert toy[0].previous is None and toy[1].previous is None and toy[2].previous.token == "1"


def test_manifest_records_generator_and_config(nuscenes_world):
    manifest = json.loads((nuscenes_world / MANIFEST).read_text())
    assert manifest["format"] == "nuscenes" and manifest["world"]["scenes"] == 3 and "generator_version" in manifest


def test_quaternions_are_yaw_only(nuscenes_world):
    nusc = open_nuscenes(nuscenes_world, VERSION)
    q = Quaternion(nusc.sample_annotation[0]["rotation"])
    assert abs(q.x) < 1e-12 and abs(q.y) < 1e-12


def test_a_table_of_the_wrong_structure_is_named(nuscenes_world, tmp_path):
    import json

    copy = tmp_path / "copy"
    shutil.copytree(nuscenes_world, copy)
    (copy / VERSION / "ego_pose.json").write_text("{}")
    with pytest.raises(DataError, match=r"ego_pose\.json: expected a JSON list of records, found a dict"):
        NuScenesDataset(copy, VERSION, "synth_val")
    shutil.copy(nuscenes_world / VERSION / "ego_pose.json", copy / VERSION / "ego_pose.json")
    records = json.loads((copy / VERSION / "sample_data.json").read_text())
    records[3]["calibrated_sensor_token"] = "nope"
    (copy / VERSION / "sample_data.json").write_text(json.dumps(records))
    with pytest.raises(
        DataError,
        match=r"sample_data\.json: record .* has calibrated_sensor_token = 'nope', which is not a token of calibrated_sensor\.json",
    ):
        NuScenesDataset(copy, VERSION, "synth_val")
