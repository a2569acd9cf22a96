"""Every bad input of issue 44 and of the earlier reliability work (issue 16 and the real-data checks), fed to the
CLI as a user would: each must exit non-zero with one line on stderr that names the file, field or value (checked
by a substring), with no "unexpected" error, no traceback and no multi-line box, and must leave nothing behind
(the output folder it was given does not exist afterwards). Nothing here trains; the results files are the tiny
worlds' ground truth as written by `smv2d data check`."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
import pytest

from smv2d.cli.app import main
from smv2d.data.av2 import write_feather

BOX_CHARS = set("╭╮╰╯│┃─━┌┐└┘")  # rich panels and tables


def run_cli(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return e.value.code or 0, out, err


@pytest.fixture(scope="module")
def good(nuscenes_world, av2_world, tmp_path_factory):
    """The ground truth of each tiny world's validation split as a results file (scores 1 with the evaluators)."""
    root = tmp_path_factory.mktemp("good")
    for argv in (
        ["data", "check", "--dataset", "nuscenes", "--dataroot", nuscenes_world, "--version", "v1.0-synth"],
        ["data", "check", "--dataset", "av2", "--dataroot", av2_world],
    ):
        with pytest.raises(SystemExit) as e:
            main([str(a) for a in argv] + ["--out", str(root)])
        assert not e.value.code
    return {"nuscenes": root / "synth_val" / "results_nusc.json", "av2": root / "val" / "detections.feather"}


@dataclass
class Ctx:
    nus: Path
    av2: Path
    good: dict
    tmp: Path

    @property
    def out(self) -> Path:
        return self.tmp / "out"

    @property
    def file(self) -> Path:
        path = self.tmp / "a_file"
        path.write_text("a file, not a folder")
        return path

    def nus_args(self, root=None) -> list:
        return ["--dataset", "nuscenes", "--dataroot", root or self.nus, "--version", "v1.0-synth"]

    def av2_args(self, root=None) -> list:
        return ["--dataset", "av2", "--dataroot", root or self.av2]

    def nus_results(self, edit: Callable[[dict], None], whole: bool = False) -> Path:
        """The good nuScenes results with ``edit`` applied to the first box (or, ``whole``, to the file's dict)."""
        results = json.loads(self.good["nuscenes"].read_text())
        if whole:
            edit(results)
        else:
            edit(next(boxes for boxes in results["results"].values() if boxes)[0])
        path = self.tmp / "theirs.json"
        path.write_text(json.dumps(results))
        return path

    def eval_nus(self, edit, whole=False) -> list:
        return ["eval", "--results", self.nus_results(edit, whole), *self.nus_args(), "--out", self.out]

    def av2_results(self, column: str, value, whole: bool = False) -> Path:
        df = pd.read_feather(self.good["av2"])
        if whole:
            df[column] = value
        else:
            df[column] = df[column].astype(object if isinstance(value, str) else df[column].dtype)
            df.loc[0, column] = value
        path = self.tmp / "theirs.feather"
        write_feather(df, path)
        return path

    def eval_av2(self, column, value, whole=False) -> list:
        return ["eval", "--results", self.av2_results(column, value, whole), *self.av2_args(), "--out", self.out]

    def av2_copy(self, column: str, value) -> Path:
        """A copy of the AV2 world whose first validation log's first annotation has ``column`` = ``value``."""
        root = self.tmp / "av2"
        shutil.copytree(self.av2, root)
        path = sorted((root / "val").glob("*/annotations.feather"))[0]
        df = pd.read_feather(path)
        if isinstance(value, str):
            df[column] = df[column].astype(object)
        df.loc[0, column] = value
        write_feather(df, path)
        return root

    def nus_copy(self, edit: Callable[[Path], None]) -> Path:
        root = self.tmp / "nus"
        shutil.copytree(self.nus, root)
        edit(root / "v1.0-synth")
        return root


def _drop_lidar_records(folder: Path) -> None:
    sensors = json.loads((folder / "sensor.json").read_text())
    lidar = {s["token"] for s in sensors if s["channel"] == "LIDAR_TOP"}
    calibs = {
        c["token"] for c in json.loads((folder / "calibrated_sensor.json").read_text()) if c["sensor_token"] in lidar
    }
    data = json.loads((folder / "sample_data.json").read_text())
    (folder / "sample_data.json").write_text(
        json.dumps([d for d in data if d["calibrated_sensor_token"] not in calibs])
    )


def _drop_scene_field(folder: Path) -> None:
    scenes = json.loads((folder / "scene.json").read_text())
    del scenes[1]["first_sample_token"]
    (folder / "scene.json").write_text(json.dumps(scenes))


def _spec(ctx: Ctx, body: str | bytes) -> Path:
    path = ctx.tmp / "mine.toml"
    if isinstance(body, bytes):
        path.write_bytes(body)
    else:
        path.write_text('table = 5\ntitle = "t"\nbase = "stereomv2d-s-r50"\nmetrics = ["mAP", "NDS"]\n' + body)
    return path


def _binary(ctx: Ctx, name: str) -> Path:
    path = ctx.tmp / name
    path.write_bytes(bytes(range(128, 256)) * 3)
    return path


def _first_sample(ctx: Ctx) -> str:
    return next(iter(json.loads(ctx.good["nuscenes"].read_text())["results"]))


def _zero_quaternion(ctx: Ctx) -> Path:
    df = pd.read_feather(ctx.good["av2"])
    df.loc[0, ["qw", "qx", "qy", "qz"]] = 0.0
    path = ctx.tmp / "theirs.feather"
    write_feather(df, path)
    return path


def _unswept(ctx: Ctx) -> Path:
    return ctx.av2_results("timestamp_ns", int(pd.read_feather(ctx.good["av2"])["timestamp_ns"].iloc[0]) + 1)


@dataclass
class Case:
    id: str
    argv: Callable[[Ctx], list]
    expect: str | Callable[[Ctx], str]
    code: int = 1
    leaves: list[str] = field(default_factory=lambda: ["out"])  # paths under tmp that must not exist afterwards


CASES = [
    # issue 44, item 1: AV2 results and annotations
    Case("i44.1-av2-results-nan", lambda c: c.eval_av2("tx_m", np.nan), "row 0 has tx_m = nan"),
    Case("i44.1-av2-results-negative-size", lambda c: c.eval_av2("length_m", -1.0), "row 0 has length_m = -1.0"),
    Case("i44.1-av2-results-unknown-category", lambda c: c.eval_av2("category", "SOFA"), "category 'SOFA'"),
    Case("i44.1-av2-results-unknown-log", lambda c: c.eval_av2("log_id", "nope-log"), "log_id 'nope-log'"),
    Case(
        "i44.1-av2-results-unswept-timestamp",
        lambda c: ["eval", "--results", _unswept(c), *c.av2_args(), "--out", c.out],
        "not an annotated sweep",
    ),
    Case("i44.1-av2-results-string-sizes", lambda c: c.eval_av2("width_m", "2", whole=True), "column width_m holds"),
    Case(
        "i44.1-av2-results-zero-quaternion",
        lambda c: ["eval", "--results", _zero_quaternion(c), *c.av2_args(), "--out", c.out],
        "qw, qx, qy, qz = 0, 0, 0, 0",
    ),
    Case(
        "i44.1-av2-results-not-a-feather",
        lambda c: ["eval", "--results", _binary(c, "x.feather"), *c.av2_args(), "--out", c.out],
        "not a readable feather file",
    ),
    Case(
        "i44.1-av2-annotations-nan",
        lambda c: ["data", "check", *c.av2_args(c.av2_copy("ty_m", np.nan)), "--out", c.out],
        "annotations.feather: row 0 has ty_m = nan",
    ),
    Case(
        "i44.1-av2-annotations-negative-size",
        lambda c: ["data", "check", *c.av2_args(c.av2_copy("height_m", -2.0)), "--out", c.out],
        "annotations.feather: row 0 has height_m = -2.0",
    ),
    Case(
        "i44.1-av2-annotations-unknown-category",
        lambda c: ["data", "check", *c.av2_args(c.av2_copy("category", "SOFA")), "--out", c.out],
        "category 'SOFA', not one of the 30 AV2 annotation categories",
    ),
    # item 2 (and 4): nuScenes results boxes the devkit would only assert on
    Case("i44.2-nus-nan-size", lambda c: c.eval_nus(lambda b: b.update(size=[float("nan"), 1, 1])), "has size [nan"),
    Case("i44.2-nus-negative-size", lambda c: c.eval_nus(lambda b: b.update(size=[-1.0, 2, 1])), "each > 0"),
    Case("i44.4-nus-string-sizes", lambda c: c.eval_nus(lambda b: b.update(size=["1", "2", "1"])), "has size ['1'"),
    Case(
        "i44.2-nus-nan-translation",
        lambda c: c.eval_nus(lambda b: b.update(translation=[1.0, float("nan"), 0])),
        "has translation [1.0, nan",
    ),
    Case("i44.2-nus-short-rotation", lambda c: c.eval_nus(lambda b: b.update(rotation=[1, 0, 0])), "4 finite numbers"),
    Case(
        "i44.2-nus-integer-score",
        lambda c: c.eval_nus(lambda b: b.update(detection_score=1)),
        "the devkit needs a float (write 1.0)",
    ),
    Case(
        "i44.2-nus-nan-score",
        lambda c: c.eval_nus(lambda b: b.update(detection_score=float("nan"))),
        "detection_score nan",
    ),
    Case("i44.2-nus-velocity", lambda c: c.eval_nus(lambda b: b.update(velocity=[1.0])), "velocity [1.0]"),
    Case(
        "i44.2-nus-attribute",
        lambda c: c.eval_nus(lambda b: b.update(attribute_name="flying")),
        "attribute_name 'flying'",
    ),
    # item 3
    Case(
        "i44.3-data-check-without-lidar-top",
        lambda c: ["data", "check", *c.nus_args(c.nus_copy(_drop_lidar_records)), "--out", c.out],
        "have no LIDAR_TOP sample_data record",
    ),
    # item 4: an output path under a file, binary specs and configs
    Case(
        "i44.4-train-work-dir-under-a-file",
        lambda c: ["train", "synth-cpu", "--work-dir", c.file / "x"],
        lambda c: f"--work-dir {c.file / 'x'}: cannot write there (not a directory: {c.file})",
    ),
    Case(
        "i44.4-eval-out-under-a-file",
        lambda c: ["eval", "--results", c.good["nuscenes"], *c.nus_args(), "--out", c.file / "x"],
        "cannot write there (not a directory",
    ),
    Case(
        "i44.4-data-synth-out-under-a-file",
        lambda c: ["data", "synth", "--out", c.file / "x", "--scenes", 2, "--frames", 2],
        "--out",
    ),
    Case(
        "i44.4-data-check-out-under-a-file",
        lambda c: ["data", "check", *c.nus_args(), "--out", c.file / "x"],
        "cannot write there (not a directory",
    ),
    Case(
        "i44.4-config-show-out-under-a-file",
        lambda c: ["config", "show", "synth-cpu", "--out", c.file / "x.toml"],
        "--out",
    ),
    Case(
        "i44.4-ablate-work-dir-under-a-file",
        lambda c: ["ablate", "query", "--profile", "smoke", "--work-dir", c.file / "x", "--device", "cpu"],
        "--work-dir",
    ),
    Case(
        "i44.4-binary-ablation-spec",
        lambda c: ["ablate", _spec(c, bytes(range(128, 256))), "--dry-run"],
        "not a text file (byte 0 is not UTF-8)",
    ),
    Case("i44.4-binary-config", lambda c: ["train", _binary(c, "cfg.toml")], "cfg.toml: not a text file"),
    Case(
        "i44.4-binary-results-json",
        lambda c: ["eval", "--results", _binary(c, "r.json"), *c.nus_args(), "--out", c.out],
        "not valid JSON",
    ),
    Case(
        "i44.4-default-world-cache-under-a-file",
        lambda c: ["data", "default"],
        "the cache of default worlds",
    ),
    # item 5
    Case(
        "i44.5-eval-results-without-a-dataset",
        lambda c: ["eval", "--results", c.good["nuscenes"], "--out", c.out],
        "say which dataset the results are scored against",
        code=2,
    ),
    # item 7: the world knobs' physical ranges
    Case(
        "i44.7-world-ego-speed",
        lambda c: ["train", "synth-cpu", "-s", "data.world_ego_speed=1e9"],
        "must be in [0, 40] m/s",
    ),
    Case(
        "i44.7-world-ego-speed-nan",
        lambda c: ["train", "synth-cpu", "-s", "data.world_ego_speed=nan"],
        "world_ego_speed",
    ),
    Case("i44.7-world-occluders", lambda c: ["train", "synth-cpu", "-s", "data.world_occluders=100000"], "0..64"),
    Case("i44.7-world-seed", lambda c: ["train", "synth-cpu", "-s", "data.world_seed=-1"], "data.world_seed: -1"),
    Case(
        "i44.7-data-synth-ego-speed",
        lambda c: ["data", "synth", "--out", c.out, "--ego-speed", "1e9"],
        "world.ego_speed = 1000000000.0",
    ),
    Case(
        "i44.7-data-synth-objects", lambda c: ["data", "synth", "--out", c.out, "--objects", 10**6], "objects_per_scene"
    ),
    # item 8
    Case(
        "i44.8-bench-full-size-and-train-step",
        lambda c: ["bench", "synth-cpu", "--full-size", "--train-step", "--out", c.out],
        "give one of them",
        code=2,
    ),
    Case(
        "i44.8-bench-train-baseline-alone",
        lambda c: ["bench", "synth-cpu", "--train-baseline", c.file, "--out", c.out],
        "add --train-step",
        code=2,
    ),
    # item 10: usage errors, one line each (they were rich boxes)
    Case("i44.10-no-such-command", lambda c: ["nope"], "No such command 'nope'", code=2),
    Case("i44.10-missing-argument", lambda c: ["train"], "Missing argument", code=2),
    Case("i44.10-no-such-option", lambda c: ["train", "synth-cpu", "--nope"], "No such option: --nope", code=2),
    Case("i44.10-not-an-integer", lambda c: ["bench", "synth-cpu", "--iters", "abc"], "'--iters'", code=2),
    Case("i44.10-below-minimum", lambda c: ["ablate", "query", "--jobs", "0"], "'--jobs'", code=2),
    Case("i44.10-eval-without-input", lambda c: ["eval"], "exactly one of --checkpoint and --results", code=2),
    Case(
        "i44.10-av2-wording",
        lambda c: ["eval", "--results", c.good["nuscenes"], *c.av2_args(), "--out", c.out],
        "an AV2 dataset's results file is a detections feather (*.feather)",
    ),
    # the earlier reliability work (issue 16, the real-data checks)
    Case("i16-unknown-key", lambda c: ["config", "show", "synth-cpu", "-s", "model.nope=1"], "unknown key model.nope"),
    Case("i16-unknown-preset", lambda c: ["config", "show", "nope"], "synth-cpu"),
    Case(
        "i16-unknown-dataset", lambda c: ["train", "synth-cpu", "--dataset", "kitti"], "data.dataset: expected one of"
    ),
    Case(
        "i16-missing-dataroot-folder",
        lambda c: ["train", "synth-cpu", "--dataset", "nuscenes", "--dataroot", c.tmp / "none"],
        "nuScenes dataroot does not exist",
    ),
    Case(
        "i16-real-format-without-dataroot",
        lambda c: ["train", "synth-cpu", "--dataset", "av2"],
        "data.dataroot is empty",
    ),
    Case("i16-bad-image-size", lambda c: ["train", "synth-cpu", "-s", "data.image_size=100x100"], "multiples of 32"),
    Case("i16-missing-checkpoint", lambda c: ["eval", "--checkpoint", c.tmp / "missing.pth"], "checkpoint not found"),
    Case("i16-garbage-checkpoint", lambda c: ["eval", "--checkpoint", c.file], "not a readable smv2d checkpoint"),
    Case(
        "i16-missing-results",
        lambda c: ["eval", "--results", c.tmp / "none.json", *c.nus_args(), "--out", c.out],
        "results file not found",
    ),
    Case(
        "i16-results-wrong-suffix",
        lambda c: ["eval", "--results", c.file, *c.nus_args(), "--out", c.out],
        "a results JSON (*.json)",
    ),
    Case(
        "i16-results-missing-a-sample",
        lambda c: c.eval_nus(lambda r: r["results"].pop(next(iter(r["results"]))), whole=True),
        "must cover exactly",
    ),
    Case(
        "i16-results-not-an-object",
        lambda c: c.eval_nus(lambda r: r.pop("meta"), whole=True),
        "not a nuScenes results file",
    ),
    Case(
        "i16-results-unknown-class",
        lambda c: c.eval_nus(lambda b: b.update(detection_name="sofa")),
        "detection_name 'sofa'",
    ),
    Case("i16-results-box-lacks-a-field", lambda c: c.eval_nus(lambda b: b.pop("velocity")), "lacks velocity"),
    Case(
        "i16-record-without-a-field",
        lambda c: ["data", "check", *c.nus_args(c.nus_copy(_drop_scene_field)), "--out", c.out],
        "lacks the field(s) first_sample_token",
    ),
    Case(
        "i16-official-split-on-a-synthetic-version",
        lambda c: ["train", "synth-cpu", *c.nus_args(), "-s", "data.train_split=val", "--work-dir", c.out],
        "is an official nuScenes split",
    ),
    Case(
        "i16-bad-device",
        lambda c: ["train", "synth-cpu", *c.nus_args(), "--device", "tpu", "--work-dir", c.out],
        "is not a device",
    ),
    Case("i16-viz-first-0", lambda c: ["viz", "-c", c.tmp / "x.pth", "--first", "0"], "--first", code=2),
    Case("i16-unknown-ablation", lambda c: ["ablate", "speed", "--dry-run"], "unknown ablation 'speed'"),
    Case(
        "i16-unknown-profile",
        lambda c: ["ablate", "fusion", "--profile", "huge", "--dry-run"],
        "unknown profile 'huge'",
    ),
    Case(
        "i16-spec-set-string",
        lambda c: ["ablate", _spec(c, '[[rows]]\nlabel = "a"\nset = "model.fusion=avg"\n'), "--dry-run"],
        "expected a list",
    ),
    Case(
        "i16-report-dir-under-a-file",
        lambda c: ["ablate", "query", "--profile", "smoke", "--work-dir", c.out, "--report-dir", c.file / "r"],
        "--report-dir",
    ),
    Case("i16-ladder-seeds", lambda c: ["ladder", "--seeds", "a,b", "--dry-run"], "--seeds", code=2),
    Case(
        "i16-bad-train-baseline",
        lambda c: ["bench", "synth-cpu", "--train-step", "--train-baseline", c.file, "--out", c.out],
        "not a train_profile.json",
    ),
    Case(
        "i16-data-synth-image-size", lambda c: ["data", "synth", "--out", c.out, "--image-size", "12"], "--image-size"
    ),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_naming_it_and_leaves_nothing(
    case, nuscenes_world, av2_world, good, tmp_path, capsys, monkeypatch
):
    ctx = Ctx(Path(nuscenes_world), Path(av2_world), good, tmp_path)
    monkeypatch.chdir(tmp_path)  # a default output folder (work_dirs/, reports/) would land here
    monkeypatch.setenv("SMV2D_CACHE", str(ctx.file / "cache"))  # the embedded world cannot be generated here
    argv = case.argv(ctx)
    code, out, err = run_cli(argv, capsys)
    lines = err.strip().splitlines()
    assert code == case.code, (argv, code, err)
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "unexpected" not in err and "Traceback" not in err and not (BOX_CHARS & set(err + out)), (err, out)
    assert " a av2 " not in err.lower()
    expect = case.expect(ctx) if callable(case.expect) else case.expect
    assert expect in err, err
    for name in case.leaves:
        assert not (tmp_path / name).exists(), f"{name} was left behind"
    assert not (tmp_path / "work_dirs").exists() and not (tmp_path / "reports").exists()


# The items of issue 44 that are behaviours rather than refusals, one test each.


def test_i44_6_a_checkpoint_records_its_dataroot_resolved_and_eval_says_when_it_is_gone(
    nuscenes_world, tmp_path, capsys, monkeypatch
):
    from test_engine import tiny

    from smv2d.engine.checkpoint import load_checkpoint
    from smv2d.engine.train import Trainer

    world = tmp_path / "data" / "world"
    shutil.copytree(nuscenes_world, world)
    monkeypatch.chdir(tmp_path / "data")
    trainer = Trainer(tiny(Path("world"), "nuscenes"), tmp_path / "w", progress=False)  # relative, as typed
    assert trainer.cfg.data.dataroot == str(world.resolve())
    checkpoint = trainer.save(periodic=False)  # the state before the first iteration: nothing trained
    assert load_checkpoint(checkpoint)["config"]["data"]["dataroot"] == str(world.resolve())
    monkeypatch.chdir(tmp_path)  # another folder: the recorded root still reads
    code, _, err = run_cli(["eval", "--checkpoint", checkpoint, "--out", tmp_path / "e"], capsys)
    assert code == 0, err
    shutil.move(world, tmp_path / "moved")
    code, _, err = run_cli(["eval", "--checkpoint", checkpoint, "--out", tmp_path / "gone"], capsys)
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert f"data.dataroot = {world.resolve()} (recorded in the checkpoint), no longer exists" in err
    assert "--dataroot DIR" in err and not (tmp_path / "gone").exists()


def test_i44_9_a_full_disk_names_the_path_and_leaves_no_eval_folder(
    nuscenes_world, good, tmp_path, capsys, monkeypatch
):
    import errno
    import os

    from smv2d.engine import evaluate as ev
    from smv2d.utils import io

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")  # as a library's writer raises it: no file name

    monkeypatch.setattr(ev, "score_results", full)
    out = tmp_path / "deep" / "eval"
    argv = ["eval", "--results", good["nuscenes"], "--dataset", "nuscenes", "--dataroot", nuscenes_world]
    code, _, err = run_cli([*argv, "--version", "v1.0-synth", "--out", out], capsys)
    assert code == 1 and err.strip() == f"error: cannot write {out}: No space left on device", err
    assert not (tmp_path / "deep").exists(), "the folders the failed evaluation created are removed"
    monkeypatch.setattr(io.os, "fsync", lambda fd: full())  # a write of our own names its file
    with pytest.raises(OSError) as e:
        io.atomic_write_text(tmp_path / "x.json", "{}")
    assert e.value.filename == str(tmp_path / "x.json") and e.value.errno == errno.ENOSPC
    assert os.listdir(tmp_path) == [], "no temporary file is left"


def test_i44_10_help_keeps_square_brackets_and_has_no_boxes(capsys):
    for argv, words in (
        (["eval", "--help"], ("[data]", "[eval]")),
        (["data", "check", "--help"], ("[data]",)),
        (["--help"], ("data", "eval")),
    ):
        code, out, err = run_cli(argv, capsys)
        assert code == 0 and all(w in out for w in words), out
        assert not (BOX_CHARS & set(out + err)), out


def test_i44_10_av2_categories_outside_the_26_are_named_in_the_eval_output(av2_world, good, tmp_path, capsys):
    root = tmp_path / "av2"
    shutil.copytree(av2_world, root)
    path = sorted((root / "val").glob("*/annotations.feather"))[0]
    df = pd.read_feather(path)
    track = df["track_uuid"] == sorted(df["track_uuid"].unique())[0]
    df.loc[track, "category"] = "OFFICIAL_SIGNALER"
    write_feather(df, path)
    out = tmp_path / "e"
    code, stdout, err = run_cli(
        ["eval", "--results", good["av2"], "--dataset", "av2", "--dataroot", root, "--out", out], capsys
    )
    assert code == 0, err
    assert f"not scored: {int(track.sum())} OFFICIAL_SIGNALER" in " ".join(stdout.split())
    assert f"| not_scored | {int(track.sum())} OFFICIAL_SIGNALER" in " ".join((out / "metrics.md").read_text().split())


def test_i44_11_two_ablate_processes_split_the_rows_between_them(tmp_path, monkeypatch):
    """While another `smv2d ablate` holds a row, this one runs the next free row instead of waiting behind it, then
    comes back to the held row (finished by the other: not trained again). The other process here finishes its row
    only once this one has started the second row, so a runner that waited would time out."""
    import dataclasses
    import subprocess
    import sys

    from smv2d.ablation import runner
    from smv2d.ablation.profiles import PROFILES
    from smv2d.ablation.spec import load_spec

    rows = [
        dataclasses.replace(r, needs=None)
        for r in runner.plan([load_spec("query")], PROFILES["smoke"], [], tmp_path / "work")["query"][:2]
    ]
    held, free = rows
    held.work_dir.mkdir(parents=True)
    go = tmp_path / "go"
    other = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import fcntl, sys, time, pathlib\n"
                "d, go = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])\n"
                "f = open(d / '.row.lock', 'w'); fcntl.flock(f, fcntl.LOCK_EX); print('locked', flush=True)\n"
                "deadline = time.time() + 20\n"
                "while not go.exists() and time.time() < deadline: time.sleep(0.05)\n"
                "(d / 'eval').mkdir(); (d / 'eval' / 'metrics.csv').write_text('mAP\\n0.5\\n')\n"
            ),
            str(held.work_dir),
            str(go),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert other.stdout.readline().strip() == "locked"
    trained, events = [], []

    def run_row(r, *args, **kwargs):
        trained.append((r.key, not runner.is_finished(held)))  # (row, the other process has not finished its row)
        go.touch()
        return 0.0

    monkeypatch.setattr(runner, "_run_row", run_row)
    runner.run({"query": rows}, 1, "cpu", lambda event, r, detail: events.append((event, r.key, detail)))
    other.wait(timeout=60)
    assert trained == [(free.key, True)], trained
    assert ("cached", held.key, "finished by another smv2d process") in events


ABLATE_WITH_A_FAKE_ROW = """
import json, os, sys, time
from pathlib import Path
from smv2d.ablation import runner
from smv2d.cli.app import main

ready, log = Path(sys.argv[1]), Path(sys.argv[2])
(ready / str(os.getpid())).touch()
deadline = time.time() + 60
while len(list(ready.iterdir())) < 2 and time.time() < deadline:  # both processes are up before any row runs
    time.sleep(0.05)

def fake_row(r, *args, **kwargs):  # a row that takes a while and finishes (no training)
    start = time.time()
    time.sleep(0.5)
    (r.work_dir / "eval").mkdir(parents=True, exist_ok=True)
    (r.work_dir / "eval" / "metrics.csv").write_text("mAP,NDS\\n0.5,0.5\\n")
    with open(log, "a") as f:
        f.write(f"{r.key} {start} {time.time()}\\n")
    return 0.5

runner._run_row = fake_row
main(sys.argv[3:])
"""


def test_i44_11_two_smv2d_ablate_processes_on_one_work_dir_each_run_a_share_of_the_rows(tmp_path):
    """`smv2d ablate` twice at once on one work dir, --jobs 1 each (a fake row runner: each row sleeps 0.5 s, then
    finishes): every row runs once, and the two processes run rows at the same time, so their jobs add up (a process
    that waits for the row the other holds runs its rows only one after the other's)."""
    import subprocess
    import sys

    script, ready = tmp_path / "ablate.py", tmp_path / "ready"
    script.write_text(ABLATE_WITH_A_FAKE_ROW)
    ready.mkdir()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(script),
                str(ready),
                str(tmp_path / f"ran{i}.txt"),
                *("ablate", "query", "--profile", "smoke", "--device", "cpu", "--work-dir", str(tmp_path / "work")),
                *("--report-dir", str(tmp_path / f"reports{i}")),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**__import__("os").environ, "SMV2D_CACHE": str(tmp_path / "cache")},
        )
        for i in (0, 1)
    ]
    outputs = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    ran = [[line.split() for line in (tmp_path / f"ran{i}.txt").read_text().splitlines()] for i in (0, 1)]
    keys = [key for rows in ran for key, *_ in rows]
    planned = {p.parent.parent.name for p in (tmp_path / "work").glob("*/eval/metrics.csv")}
    assert sorted(keys) == sorted(planned) and len(planned) >= 6, ran  # each row once
    overlap = sum(
        max(0.0, min(float(a[2]), float(b[2])) - max(float(a[1]), float(b[1]))) for a in ran[0] for b in ran[1]
    )
    assert overlap >= 1.0, f"the processes ran their rows one after the other (overlap {overlap:.2f} s): {ran}"
