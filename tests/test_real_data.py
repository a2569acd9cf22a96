"""Real data as users bring it: AV2's 26 categories, scoring an external results file, a required dataroot,
camera-only copies, rescaled images, split clashes and missing maps caught before inference, printed
precision and a log off a terminal. Each test writes its own odd copy of the tiny synthetic worlds."""

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from test_engine import run_cli, tiny

from smv2d.config import apply_overrides, dump
from smv2d.data.av2 import write_feather
from smv2d.data.classes import AV2_CLASS_NAMES, class_names
from smv2d.data.nuscenes_dataset import NuScenesDataset
from smv2d.engine.evaluate import evaluate, evaluate_results
from smv2d.engine.train import Trainer
from smv2d.errors import ConfigError, DataError


def test_the_av2_class_set_is_av2s_26_evaluation_categories():
    from av2.evaluation import SensorCompetitionCategories

    assert AV2_CLASS_NAMES == tuple(c.value for c in SensorCompetitionCategories)
    assert len(class_names("av2")) == 26 and len(class_names("nuscenes")) == 10
    from smv2d.config import PRESETS
    from smv2d.model.build import build_model

    for preset, n in (("synth-av2-cpu", 26), ("synth-cpu", 10)):
        model = build_model(apply_overrides(PRESETS[preset], ["model.decoder_layers=1"]))
        assert model.head.num_classes == n and model.detector2d.num_classes == n


def _av2_copy_with_other_categories(av2_world, tmp_path) -> tuple[Path, set[str]]:
    """The tiny AV2 world with whole tracks relabelled to categories outside the nuScenes ten."""
    root = tmp_path / "av2"
    shutil.copytree(av2_world, root)
    relabelled = set()
    for path in sorted((root / "val").glob("*/annotations.feather")):
        df = pd.read_feather(path)
        tracks = sorted(df["track_uuid"].unique())
        for track, category in zip(tracks, ("BOLLARD", "BICYCLIST", "SIGN", "STROLLER")):
            df.loc[df["track_uuid"] == track, "category"] = category
            relabelled.add(category)
        write_feather(df, path)
    return root, relabelled


def test_data_check_scores_av2_ground_truth_1_over_every_category_present(av2_world, tmp_path, capsys):
    root, relabelled = _av2_copy_with_other_categories(av2_world, tmp_path)
    out = tmp_path / "check"
    code, stdout, err = run_cli(
        ["data", "check", "--dataset", "av2", "--dataroot", str(root), "--out", str(out)], capsys
    )  # the shortcut selects AV2's val folder
    assert code == 0, err
    summary = json.loads((out / "val" / "metrics_summary.json").read_text())
    present = set(pd.concat([pd.read_feather(p) for p in (root / "val").glob("*/annotations.feather")])["category"])
    assert relabelled <= set(summary["categories"]) <= present
    assert summary["mAP"] == 1.0 and set(summary["per_category_AP"].values()) == {1.0}, summary["per_category_AP"]
    assert "mAP 1.0000" in stdout and "BOLLARD" in stdout  # the per-class table lists the 26


@pytest.mark.parametrize("fmt", ["nuscenes", "av2"])
def test_eval_results_reproduces_the_checkpoint_eval(fmt, nuscenes_world, av2_world, tmp_path, capsys):
    world = nuscenes_world if fmt == "nuscenes" else av2_world
    cfg = tiny(world, fmt, "train.max_iters=2")
    Trainer(cfg, tmp_path / "w", progress=False).run()
    split = cfg.data.val_split
    by_checkpoint = evaluate(tmp_path / "w" / "latest.pth", progress=False)
    name = "results_nusc.json" if fmt == "nuscenes" else "detections.feather"
    external = tmp_path / "theirs" / name
    external.parent.mkdir()
    shutil.copy(by_checkpoint["out_dir"] / name, external)
    code, _, err = run_cli(
        [
            "eval",
            "--results",
            str(external),
            "--config",
            str(dump(cfg, tmp_path / "cfg.toml")),
            "--out",
            str(tmp_path / "scored"),
            "--report",
        ],
        capsys,
    )
    assert code == 0, err
    a = json.loads((by_checkpoint["out_dir"] / "metrics_summary.json").read_text())
    b = json.loads((tmp_path / "scored" / "metrics_summary.json").read_text())
    a.pop("diagnostics")
    a.pop("detection_2d", None)  # the 2D metrics read the checkpoint's proposals; a results file has no 2D boxes
    if fmt == "nuscenes":
        for s in (a, b):
            s.pop("eval_time"), s.pop("meta")
    assert a == b
    csv_a, csv_b = (pd.read_csv(d / "metrics.csv") for d in (by_checkpoint["out_dir"], tmp_path / "scored"))
    metrics = [c for c in csv_b.columns if c == "mAP" or c.startswith("AP/")]
    assert len(metrics) > 3 and csv_a[metrics].equals(csv_b[metrics])
    assert (tmp_path / "scored" / ("table1_main.md" if fmt == "nuscenes" else "table3_av2.md")).is_file()
    assert "external results file" in (tmp_path / "scored" / "metrics.md").read_text()
    if fmt == "nuscenes":  # a results file that misses a sample of the split: one line, before the devkit
        results = json.loads(external.read_text())
        results["results"].pop(next(iter(results["results"])))
        external.write_text(json.dumps(results))
        with pytest.raises(
            DataError,
            match=rf"{external}: the results must cover exactly the \d+ samples of split "
            f"'{split}' \\(1 missing",
        ):
            evaluate_results(external, cfg, progress=False)
    code, _, err = run_cli(["eval", "--config", "synth-cpu"], capsys)
    assert code == 2 and "exactly one of --checkpoint and --results" in err


def test_real_formats_need_their_dataroot_and_synthetic_ones_refuse_one(nuscenes_world, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for argv in (
        ["train", "stereomv2d-s-r50", "--dataset", "nuscenes"],
        ["train", "synth-cpu", "--dataset", "av2"],
        ["data", "check", "--dataset", "nuscenes", "--version", "v1.0-mini"],
    ):
        code, out, err = run_cli(argv, capsys)
        assert (
            code == 1 and "data.dataroot is empty with data.dataset = " in err and "embedded synthetic world" in err
        ), err
        assert len(err.strip().splitlines()) == 1, err
    code, _, err = run_cli(["train", "synth-cpu", "--set", f"data.dataroot={nuscenes_world}"], capsys)
    assert code == 1 and "the synthetic names open the embedded world and take no dataroot" in err
    assert "--dataset nuscenes --dataroot DIR --version v1.0-synth" in err
    code, _, err = run_cli(["train", "synth-cpu", "--dataset", "synth", "--version", "v1.0-mini"], capsys)
    assert (
        code == 1
        and "data.version = 'v1.0-mini' with data.dataset = synth: the embedded world's version is v1.0-synth" in err
    )
    assert not (tmp_path / "work_dirs").exists(), "nothing is written for a run that cannot start"


def _without_lidar_records(world, tmp_path) -> Path:
    root = tmp_path / "no_lidar"
    shutil.copytree(world, root)
    folder = root / "v1.0-synth"
    sensors = json.loads((folder / "sensor.json").read_text())
    lidar = {s["token"] for s in sensors if s["channel"] == "LIDAR_TOP"}
    calibs = json.loads((folder / "calibrated_sensor.json").read_text())
    lidar_calibs = {c["token"] for c in calibs if c["sensor_token"] in lidar}
    data = json.loads((folder / "sample_data.json").read_text())
    kept = [d for d in data if d["calibrated_sensor_token"] not in lidar_calibs]
    assert 0 < len(kept) < len(data)
    (folder / "sample_data.json").write_text(json.dumps(kept))
    shutil.rmtree(root / "samples" / "LIDAR_TOP")
    return root


def test_a_copy_without_lidar_trains_and_its_eval_stops_before_inference(nuscenes_world, tmp_path, monkeypatch):
    root = _without_lidar_records(nuscenes_world, tmp_path)
    with pytest.warns(UserWarning, match="has no LIDAR_TOP sample_data; its ego frame is the ego pose of CAM_FRONT"):
        ds = NuScenesDataset(root, "v1.0-synth", "synth_val")
        sample = ds[1]
    full = NuScenesDataset(nuscenes_world, "v1.0-synth", "synth_val")[1]

    def world_centres(s):
        return s.gt.centers @ s.current.ego_to_global[:3, :3].T + s.current.ego_to_global[:3, 3]

    assert np.allclose(world_centres(sample), world_centres(full), atol=1e-6)  # the same boxes in the world
    assert len(sample.current.cameras) == 6
    cfg = tiny(root, "nuscenes", "train.max_iters=1")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        Trainer(cfg, tmp_path / "w", progress=False).run()

    import smv2d.model.stereomv2d as stereomv2d

    def no_inference(*args, **kwargs):
        raise AssertionError("inference ran before the check")

    monkeypatch.setattr(stereomv2d.StereoMV2D, "forward", no_inference)
    with pytest.raises(DataError, match="of split 'synth_val' have no LIDAR_TOP sample_data record .* training works"):
        evaluate(tmp_path / "w" / "latest.pth", progress=False)


def test_a_record_without_a_required_field_is_one_line_naming_table_field_and_record(nuscenes_world, tmp_path, capsys):
    root = tmp_path / "minimal"
    shutil.copytree(nuscenes_world, root)
    path = root / "v1.0-synth" / "scene.json"
    scenes = json.loads(path.read_text())
    del scenes[1]["first_sample_token"]
    path.write_text(json.dumps(scenes))
    code, _, err = run_cli(
        [
            "data",
            "check",
            "--dataset",
            "nuscenes",
            "--dataroot",
            str(root),
            "--version",
            "v1.0-synth",
            "--out",
            str(tmp_path / "out"),
        ],
        capsys,
    )
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert str(path) in err and repr(scenes[1]["token"]) in err and "lacks the field(s) first_sample_token" in err


def _frame_images(root, version="v1.0-synth"):
    from smv2d.data.loader import TorchDataset

    return TorchDataset(NuScenesDataset(root, version, "synth_val"), (128, 64))[0]["current"]["images"].float()


def test_rescaled_images_are_read_as_such_and_other_sizes_stop(nuscenes_world, tmp_path):
    from smv2d.utils.once import forget

    root = tmp_path / "half"
    shutil.copytree(nuscenes_world, root)
    images = sorted((root / "samples").glob("CAM_*/*.jpg"))
    for path in images:  # a downsampled copy, records unchanged (192x96)
        with Image.open(path) as im:
            im.convert("RGB").resize((im.width // 2, im.height // 2), Image.BILINEAR).save(path, quality=95)
    forget("rescaled")
    with pytest.warns(UserWarning, match="decoded 96x48, recorded 192x96: read as a uniformly rescaled copy") as said:
        half = _frame_images(root)
        _frame_images(root)
    assert len([w for w in said if "rescaled copy" in str(w.message)]) == 1, "said once"
    full = _frame_images(nuscenes_world)
    assert half.shape == full.shape
    assert (half == 0).float().mean() <= (full == 0).float().mean() + 0.01, "no padding fed as image"
    assert (half - full).abs().mean() < 12, "the same scene, only blurrier"

    first = Path(NuScenesDataset(root, "v1.0-synth", "synth_val")[0].current.cameras[0].image_path)
    with Image.open(first) as im:
        im.crop((0, 0, im.width, im.height // 2)).save(first)  # another aspect: not a rescale of the record
    with pytest.raises(DataError, match=f"{first}: decoded 96x24, but its record says 192x96: not a uniform rescale"):
        _frame_images(root)


def test_split_clashes_and_missing_maps_fail_before_any_model_work(nuscenes_world, av2_world, tmp_path, monkeypatch):
    mini = tmp_path / "mini"
    shutil.copytree(nuscenes_world, mini)
    (mini / "v1.0-synth").rename(mini / "v1.0-mini")
    splits = json.loads((mini / "v1.0-mini" / "splits.json").read_text())
    (mini / "v1.0-mini" / "splits.json").write_text(json.dumps({**splits, "val": splits["synth_val"]}))
    cfg = tiny(mini, "nuscenes", "data.version=v1.0-mini")
    with pytest.raises(
        DataError, match="defines split 'val', which is also an official nuScenes split name.*rename it"
    ):
        Trainer(apply_overrides(cfg, ["data.train_split=val"]), tmp_path / "w0", progress=False)
    with pytest.raises(
        DataError, match="split 'train' is an official nuScenes split of another version than v1.0-mini"
    ):
        Trainer(apply_overrides(cfg, ["data.train_split=train"]), tmp_path / "w1", progress=False)
    assert not (tmp_path / "w0").exists() and not (tmp_path / "w1").exists()

    root = tmp_path / "av2"
    shutil.copytree(av2_world, root)
    cfg = tiny(root, "av2", "train.max_iters=1")
    Trainer(cfg, tmp_path / "w", progress=False).run()
    log = sorted((root / "val").iterdir())[-1]
    shutil.rmtree(log / "map")
    import smv2d.model.stereomv2d as stereomv2d

    def no_inference(*args, **kwargs):
        raise AssertionError("inference ran before the check")

    monkeypatch.setattr(stereomv2d.StereoMV2D, "forward", no_inference)
    with pytest.raises(DataError, match=f"{log / 'map'}: no vector map"):
        evaluate(tmp_path / "w" / "latest.pth", progress=False)
    assert not (tmp_path / "w" / "eval_val" / "detections.feather").exists()


def test_a_checkpoint_scores_only_on_its_own_class_set(nuscenes_world, av2_world, tmp_path):
    Trainer(tiny(nuscenes_world, "nuscenes", "train.max_iters=1"), tmp_path / "w", progress=False).run()
    data = tiny(av2_world, "av2").data
    with pytest.raises(
        ConfigError, match="trained on data.dataset = nuscenes \\(10 nuscenes classes\\).*av2 \\(26 av2"
    ):
        evaluate(tmp_path / "w" / "latest.pth", data, progress=False)


def test_printed_metrics_have_4_decimals_and_files_keep_full_precision(tmp_path):
    from smv2d.report.metrics import write_metrics

    md, csv = write_metrics(
        tmp_path,
        {"mAP": 0.12807602883142405, "NDS": 0.5, "AP/car": 0.333333333333},
        {"dataset": "synth", "preset": "synth-cpu"},
    )
    text = md.read_text()
    assert "0.1281" in text and "0.3333" in text and "0.12807602883" not in text
    assert "0.12807602883142405" in csv.read_text()


def test_training_off_a_terminal_logs_a_line_every_log_interval(nuscenes_world, tmp_path, capsys):
    Trainer(tiny(nuscenes_world, "nuscenes", "train.max_iters=4", "train.log_interval=2"), tmp_path / "w").run()
    lines = [l for l in capsys.readouterr().out.splitlines() if l.startswith("train ")]
    assert len(lines) == 2 and "iteration 2/4 loss " in lines[0] and "iteration 4/4" in lines[1], lines
    assert all(" it/s " in l and " ETA 0:00:" in l for l in lines)
