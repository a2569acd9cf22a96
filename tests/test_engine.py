"""`smv2d train` / `smv2d eval`: smoke runs through the official evaluators on nuScenes- and AV2-format
worlds, exact resume after a kill, torchrun with 2 CPU processes, and the bad-input errors."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from smv2d.cli.app import main
from smv2d.config import PRESETS, apply_overrides, dump
from smv2d.engine.checkpoint import load_checkpoint
from smv2d.engine.evaluate import evaluate, load_model
from smv2d.engine.train import Trainer, TrainingError
from smv2d.errors import CheckpointError, ConfigError, DataError

TINY = [
    "model.detector=oracle",  # the engine's mechanics; the learned detector's path: tests/test_pipeline.py
    "model.fpn_channels=32",
    "model.embed_dims=32",
    "model.num_heads=2",
    "model.ffn_dims=64",
    "model.decoder_layers=1",
    "model.pe_depth_bins=8",
    "data.image_size=128x64",
    "model.max_proposals_per_view=10",
    "train.log_interval=1",
    "train.warmup_iters=2",
    "model.oracle_drop=0.0",
]
SMV2D = [str(Path(sys.executable).parent / "smv2d")]


def tiny(world, fmt="nuscenes", *extra):
    data = (
        ["data.dataset=nuscenes", "data.version=v1.0-synth"]
        if fmt == "nuscenes"
        else [
            "data.dataset=av2",
            "data.version=",
            "data.train_split=train",
            "data.val_split=val",
            "data.point_cloud_range=[-152.4, -152.4, -5.0, 152.4, 152.4, 3.0]",
        ]
    )
    return apply_overrides(PRESETS["synth-cpu"], [*TINY, *data, f"data.dataroot={world}", *extra])


def run_cli(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out, err = capsys.readouterr()
    return e.value.code or 0, out, err


@pytest.mark.parametrize("fmt", ["nuscenes", "av2"])
def test_smoke_train_and_eval_through_the_official_evaluator(fmt, nuscenes_world, av2_world, tmp_path, capsys):
    world = nuscenes_world if fmt == "nuscenes" else av2_world
    cfg_path = dump(tiny(world, fmt, "train.max_iters=4", "train.checkpoint_interval=2"), tmp_path / "cfg.toml")
    work = tmp_path / "work"
    code, out, err = run_cli(["train", str(cfg_path), "--work-dir", str(work)], capsys)
    assert code == 0, err
    assert {"latest.pth", "iter_0000002.pth", "iter_0000004.pth", "config.toml", "metrics.jsonl"} <= {
        p.name for p in work.iterdir()
    }
    lines = [json.loads(l) for l in (work / "metrics.jsonl").read_text().splitlines()]
    assert [l["iteration"] for l in lines] == [1, 2, 3, 4] and all(l["loss"] > 0 for l in lines)
    code, out, err = run_cli(["eval", "--checkpoint", str(work / "latest.pth"), "--report"], capsys)
    assert code == 0, err
    split = "synth_val" if fmt == "nuscenes" else "val"
    ev = work / f"eval_{split}"
    summary = json.loads((ev / "metrics_summary.json").read_text())
    assert (ev / ("results_nusc.json" if fmt == "nuscenes" else "detections.feather")).is_file()
    md, csv = (ev / "metrics.md").read_text(), (ev / "metrics.csv").read_text()
    assert "oracle" in md and "mAP" in csv
    if fmt == "nuscenes":
        assert 0.0 <= summary["mean_ap"] <= 1.0 and 0.0 <= summary["nd_score"] <= 1.0
        assert (ev / "table1_main.md").is_file() and "paper (Table I)" in (ev / "table1_main.md").read_text()
        # the velocity diagnostic: mAVE / mAAE beside those of the same boxes with zero velocity
        velocity = summary["diagnostics"]["velocity"]
        assert velocity["mAVE"] == summary["tp_errors"]["vel_err"] and velocity["mAVE_zero_velocity"] >= 0
        assert "velocity.mAVE_zero_velocity" in md
        # ours: the tracker's velocities (eval.box_velocity = tracker) score through the same evaluator
        code, out, err = run_cli(
            ["eval", "--checkpoint", str(work / "latest.pth"), "--set", "eval.box_velocity=tracker",
             "--out", str(tmp_path / "tracked")], capsys,
        )  # fmt: skip
        assert code == 0, err
        tracked = json.loads((tmp_path / "tracked" / "metrics_summary.json").read_text())
        assert tracked["mean_ap"] == summary["mean_ap"]  # the boxes are the same; only their velocities differ
    else:
        assert 0.0 <= summary["mAP"] <= 1.0 and 0.0 <= summary["CDS"] <= 1.0
        assert (ev / "table3_av2.md").is_file()
    assert "mAP" in out and "Temporal-stereo diagnostics" in out and "matching_top1_accuracy" in out
    assert "## Temporal-stereo diagnostics" in md


def _weights(path):
    return load_checkpoint(path)["model"]


def test_killed_training_resumes_to_the_same_weights(nuscenes_world, tmp_path):
    cfg = tiny(nuscenes_world, "nuscenes", "train.max_iters=24", "train.checkpoint_interval=4")
    cfg_path = dump(cfg, tmp_path / "cfg.toml")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    base = [*SMV2D, "train", str(cfg_path)]
    subprocess.run([*base, "--work-dir", str(tmp_path / "straight")], check=True, env=env, capture_output=True)

    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [*base, "--work-dir", str(killed)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 120
    while not (killed / "latest.pth").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    at_kill = int(load_checkpoint(killed / "latest.pth")["iteration"])
    assert 4 <= at_kill < 24, "the run must be killed part-way"
    stale = killed / ".iter_0000008.pth.k1ll3d.tmp"  # what a kill during a checkpoint write leaves
    stale.write_bytes(b"\0" * 1000)
    subprocess.run([*base, "--work-dir", str(killed), "--resume"], check=True, env=env, capture_output=True)
    assert not [p for p in killed.iterdir() if p.name.endswith(".tmp")], "no temp file remains after the resume"

    a, b = _weights(tmp_path / "straight" / "latest.pth"), _weights(killed / "latest.pth")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-5, msg=k)
    log = [json.loads(l)["iteration"] for l in (killed / "metrics.jsonl").read_text().splitlines()]
    assert log == list(range(1, 25)), "each iteration is logged once across the resume"


def test_sigterm_stops_training_with_a_checkpoint_that_resumes(nuscenes_world, tmp_path):
    """SIGTERM (a cluster's preemption) part-way: the iteration in progress finishes, its checkpoint is written
    (none was due: checkpoint_interval is past the end), the exit status is 143; --resume ends with the weights
    of an uninterrupted run."""
    cfg = tiny(
        nuscenes_world, "nuscenes", "train.max_iters=16", "train.checkpoint_interval=100", "train.log_interval=1"
    )
    cfg_path = dump(cfg, tmp_path / "cfg.toml")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    base = [*SMV2D, "train", str(cfg_path)]
    subprocess.run([*base, "--work-dir", str(tmp_path / "straight")], check=True, env=env, capture_output=True)

    stopped = tmp_path / "stopped"
    proc = subprocess.Popen(
        [*base, "--work-dir", str(stopped)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    log, deadline = stopped / "metrics.jsonl", time.time() + 120
    while (
        time.time() < deadline and proc.poll() is None and not (log.exists() and len(log.read_text().splitlines()) >= 3)
    ):
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 128 + signal.SIGTERM, err
    at_stop = int(load_checkpoint(stopped / "latest.pth")["iteration"])
    assert 3 <= at_stop < 16, "stopped part-way, at the end of an iteration"
    assert "stopped by SIGTERM" in err and "--resume" in err
    subprocess.run([*base, "--work-dir", str(stopped), "--resume"], check=True, env=env, capture_output=True)
    a, b = _weights(tmp_path / "straight" / "latest.pth"), _weights(stopped / "latest.pth")
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-5, msg=k)


def test_stop_requests_turn_the_first_signal_into_a_flag_and_the_second_into_an_interrupt():
    import os as _os

    from smv2d.utils.signals import stop_requests

    before = signal.getsignal(signal.SIGTERM)
    with stop_requests() as stop:
        assert not stop
        _os.kill(_os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
        assert stop and stop.name == "SIGTERM"
        with pytest.raises(KeyboardInterrupt):  # SIGTERM again: a job started with `&` ignores SIGINT
            _os.kill(_os.getpid(), signal.SIGTERM)
            time.sleep(0.5)
    assert signal.getsignal(signal.SIGTERM) is before


def test_trim_log_keeps_the_records_up_to_the_checkpoint(tmp_path):
    from smv2d.engine.train import trim_log

    log = tmp_path / "metrics.jsonl"
    log.write_text("".join(json.dumps({"iteration": i}) + "\n" for i in (1, 2, 3, 4, 5, 6)) + '{"iterat')
    trim_log(log, 4)
    assert [json.loads(l)["iteration"] for l in log.read_text().splitlines()] == [1, 2, 3, 4]
    trim_log(tmp_path / "missing.jsonl", 3)  # no log yet: nothing to do


def test_identical_runs_write_byte_identical_checkpoints(nuscenes_world, tmp_path):
    import hashlib

    digests = []
    for run in ("a", "b"):
        Trainer(
            tiny(nuscenes_world, "nuscenes", "train.max_iters=2", "train.checkpoint_interval=2"),
            tmp_path / run,
            progress=False,
        ).run()
        digests.append(hashlib.sha256((tmp_path / run / "latest.pth").read_bytes()).hexdigest())
    assert digests[0] == digests[1]


def _copy_of(world):
    return ["--dataset", "nuscenes", "--dataroot", str(world), "--version", "v1.0-synth"]


def test_data_check_decodes_every_image_and_names_the_bad_ones(nuscenes_world, tmp_path, capsys):
    code, out, err = run_cli(["data", "check", *_copy_of(nuscenes_world), "--out", str(tmp_path / "ok")], capsys)
    assert code == 0 and "camera images decode at their recorded sizes" in out, err
    world = tmp_path / "world"
    shutil.copytree(nuscenes_world, world)
    from smv2d.data.nuscenes_dataset import NuScenesDataset

    original = Path(NuScenesDataset(nuscenes_world, "v1.0-synth", "synth_val")[0].current.cameras[0].image_path)
    broken = world / original.relative_to(nuscenes_world)
    data = broken.read_bytes()
    broken.write_bytes(data[: len(data) // 2])  # truncated: the header is fine, the scan ends early
    code, out, err = run_cli(["data", "check", *_copy_of(world), "--out", str(tmp_path / "bad")], capsys)
    assert code == 1 and str(broken) in out + err and "cannot be decoded" in out + err, (out, err)
    assert "1 of the split's images cannot be used" in err


def test_an_official_split_name_on_a_copy_with_its_own_scenes_is_refused_before_training(
    nuscenes_world, tmp_path, capsys
):
    code, _, err = run_cli(
        [
            "train",
            "synth-cpu",
            *_copy_of(nuscenes_world),
            "--set",
            "data.train_split=train",
            "--work-dir",
            str(tmp_path / "w"),
        ],
        capsys,
    )
    assert code == 1 and "split 'train' is an official nuScenes split, but" in err and "not an official version" in err
    assert "valid here: synth_train, synth_val" in err and "Traceback" not in err
    assert not (tmp_path / "w").exists()
    from smv2d.data.nuscenes_dataset import NuScenesDataset

    with pytest.raises(DataError, match="split 'val' is an official nuScenes split, but .* not an official version"):
        NuScenesDataset(nuscenes_world, "v1.0-synth", "val")  # what `eval --split val` builds
    with pytest.raises(DataError, match="unknown split 'nope'.*valid: synth_train, synth_val$"):
        NuScenesDataset(nuscenes_world, "v1.0-synth", "nope")  # the official names are not offered here


def test_devices_are_checked_up_front(nuscenes_world, tmp_path, capsys):
    code, _, err = run_cli(
        ["train", "synth-cpu", *_copy_of(nuscenes_world), "--device", "tpu", "--work-dir", str(tmp_path / "w")], capsys
    )
    assert code == 1 and "--device 'tpu' is not a device" in err and "valid: auto, cpu, cuda or cuda:N" in err
    assert not (tmp_path / "w").exists()
    if not torch.cuda.is_available():
        code, _, err = run_cli(
            ["train", "synth-cpu", *_copy_of(nuscenes_world), "--device", "cuda", "--work-dir", str(tmp_path / "w")],
            capsys,
        )
        assert code == 1 and "no CUDA device is available on this machine" in err
    code, _, err = run_cli(["viz", "-c", str(tmp_path / "x.pth"), "--first", "0"], capsys)
    assert code == 2 and "--first" in err
    for argv in (
        ["bench", "synth-cpu", "--device", "gpu"],
        ["ladder", "--device", "tpu", "--dry-run"],
        ["ablate", "query", "--device", "tpu", "--dry-run"],
    ):
        code, _, err = run_cli(argv, capsys)
        assert code == 1 and "is not a device" in err, argv


def test_torchrun_two_cpu_processes(nuscenes_world, tmp_path):
    cfg = tiny(
        nuscenes_world,
        "nuscenes",
        "train.max_iters=3",
        "train.checkpoint_interval=3",
        "train.mode=pair",
        "train.stream_scenes=1",
    )
    cfg_path = dump(cfg, tmp_path / "cfg.toml")
    work = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "smv2d.cli.app",
            "train",
            str(cfg_path),
            "--work-dir",
            str(work),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = load_checkpoint(work / "latest.pth")
    assert ckpt["world_size"] == 2 and ckpt["iteration"] == 3
    assert sorted(p.name for p in work.glob("*.pth")) == ["iter_0000003.pth", "latest.pth"]
    lines = (work / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 3  # rank 0 only


def test_nan_loss_stops_with_a_clear_error_and_keeps_the_last_good_checkpoint(nuscenes_world, tmp_path, monkeypatch):
    cfg = tiny(nuscenes_world, "nuscenes", "train.max_iters=6", "train.checkpoint_interval=2")
    trainer = Trainer(cfg, tmp_path / "w", progress=False)
    forward = trainer.model.forward
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        out = forward(*args, **kwargs)
        if kwargs.get("compute_loss") is not False:  # not pair mode's previous-frame pass
            calls["n"] += 1
            if calls["n"] == 3:
                out["losses"]["loss"] = out["losses"]["loss"] * float("nan")
        return out

    monkeypatch.setattr(trainer.model, "forward", poisoned)
    with pytest.raises(TrainingError, match="non-finite loss .* at iteration 3.*last good checkpoint stays"):
        trainer.run()
    assert int(load_checkpoint(tmp_path / "w" / "latest.pth")["iteration"]) == 2
    assert not (tmp_path / "w" / "iter_0000004.pth").exists()


@pytest.mark.parametrize("query, reads_history", [("mono", False), ("mixed", True)])
def test_pair_mode_runs_the_previous_frame_only_for_a_model_that_reads_it(
    query, reads_history, nuscenes_world, tmp_path, monkeypatch
):
    cfg = tiny(
        nuscenes_world,
        "nuscenes",
        "train.mode=pair",
        "train.stream_scenes=1",
        f"model.query={query}",
        "train.max_iters=3",
    )
    trainer = Trainer(cfg, tmp_path / "w", progress=False)
    calls = []
    previous = trainer.model.memory_from_previous
    monkeypatch.setattr(trainer.model, "memory_from_previous", lambda batch: calls.append(1) or previous(batch))
    trainer.run()
    assert trainer.needs_previous is reads_history and bool(calls) is reads_history
    with_history = next(i for i in range(len(trainer.dataset)) if trainer.dataset[i]["previous"] is not None)
    assert ("images" in trainer.dataset[with_history]["previous"]) is reads_history


def test_bad_checkpoints(nuscenes_world, tmp_path, capsys):
    code, _, err = run_cli(["eval", "--checkpoint", str(tmp_path / "missing.pth")], capsys)
    assert code == 1 and "checkpoint not found" in err
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"definitely not a checkpoint")
    code, _, err = run_cli(["eval", "--checkpoint", str(bad)], capsys)
    assert code == 1 and "not a readable smv2d checkpoint" in err and len(err.strip().splitlines()) == 1
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match="not an smv2d checkpoint"):
        load_checkpoint(tmp_path / "other.pth")

    cfg = tiny(nuscenes_world, "nuscenes", "train.max_iters=1")
    Trainer(cfg, tmp_path / "w", progress=False).run()
    ckpt = tmp_path / "w" / "latest.pth"
    with pytest.raises(
        CheckpointError,
        match=r"differs from the requested one in model.fusion \(checkpoint 'statistic', requested 'avg'\)",
    ):
        load_model(ckpt, apply_overrides(cfg, ["model.fusion=avg"]))
    code, _, err = run_cli(["eval", "--checkpoint", str(ckpt), "--config", "synth-cpu"], capsys)
    assert code == 1 and "differs from the requested one" in err
    # without --config, --set changes the checkpoint's own config, but only where the weights still fit
    code, _, err = run_cli(["eval", "--checkpoint", str(ckpt), "--set", "model.track_velocity=true"], capsys)
    assert code == 1 and "with the overrides ['model.track_velocity=true']" in err and "only settings that keep" in err
    code, _, err = run_cli(
        [
            "eval",
            "--checkpoint",
            str(ckpt),
            "--set",
            "model.motion_velocity=oracle",
            "--set",
            "model.motion_compensation=false",
        ],
        capsys,
    )
    assert code == 1 and "model.motion_velocity" in err and "set model.motion_compensation = true" in err
    # resuming with another experiment, or starting over an existing run, is refused
    with pytest.raises(CheckpointError, match="cannot resume, the config differs in model.stereo_depths"):
        Trainer(apply_overrides(cfg, ["model.stereo_depths=4"]), tmp_path / "w", resume=True, progress=False).run()
    with pytest.raises(CheckpointError, match="exists: pass --resume"):
        Trainer(cfg, tmp_path / "w", progress=False).run()


def test_bad_datasets(nuscenes_world, tmp_path, capsys):
    code, _, err = run_cli(["train", "synth-cpu", "--dataset", "kitti"], capsys)
    assert code == 1 and 'data.dataset: expected one of "synth", "synth-av2", "nuscenes", "av2"' in err
    code, _, err = run_cli(
        ["train", "synth-cpu", "--dataset", "nuscenes", "--dataroot", str(tmp_path / "none")], capsys
    )
    assert code == 1 and "nuScenes dataroot does not exist" in err
    world = tmp_path / "world"
    shutil.copytree(nuscenes_world, world)
    splits = json.loads((world / "v1.0-synth" / "splits.json").read_text())
    (world / "v1.0-synth" / "splits.json").write_text(json.dumps({**splits, "synth_empty": []}))
    with pytest.raises(DataError, match="split 'synth_empty' has no samples"):
        Trainer(tiny(world, "nuscenes", "data.train_split=synth_empty"), tmp_path / "w", progress=False)
    assert not (tmp_path / "w").exists(), "nothing is written for a run that cannot start"


def test_eval_streams_scenes_and_reports_prior_depth_errors(nuscenes_world, tmp_path):
    cfg = tiny(nuscenes_world, "nuscenes", "train.max_iters=2")
    Trainer(cfg, tmp_path / "w", progress=False).run()
    result = evaluate(tmp_path / "w" / "latest.pth", progress=False)
    row = result["row"]
    assert row["FPS"] > 0 and row["median_depth_err_mono"] >= 0 and row["median_depth_err_fused"] >= 0
    assert 0 <= row["matching_top1"] <= 1
    summary = json.loads((result["out_dir"] / "metrics_summary.json").read_text())
    assert {"matching_top1_accuracy", "depth_errors_m", "gate"} <= set(summary["diagnostics"])
    proposals = summary["diagnostics"]["proposals"]  # the oracle detector: every GT box the size rule allows, jittered
    assert proposals["recall_iou50_min_size"] >= 0.9 and row["proposal_recall"] == proposals["recall_iou50"]
    assert result["provenance"]["samples"] == 8 and result["provenance"]["detector"] == "oracle"
    # a test-time oracle (ours) on the same weights: --set reaches the model, and the provenance says so
    oracle = evaluate(
        tmp_path / "w" / "latest.pth",
        out_dir=tmp_path / "oracle",
        progress=False,
        overrides=["model.motion_velocity=oracle"],
    )
    assert oracle["provenance"]["overrides"] == "model.motion_velocity=oracle"
    assert "overrides" not in result["provenance"]


def test_eval_with_stored_features_gives_the_same_detections_without_fps(nuscenes_world, tmp_path):
    """smv2d eval --stored-features (ours): a frozen image stage's features read from its store, as in training."""
    cfg = tiny(nuscenes_world, "nuscenes", "train.max_iters=2")
    Trainer(cfg, tmp_path / "plain", progress=False).run()
    with pytest.raises(ConfigError, match="--stored-features .*model.freeze_image_stage=False"):
        evaluate(tmp_path / "plain" / "latest.pth", out_dir=tmp_path / "x", progress=False, stored_features=True)
    frozen = apply_overrides(
        cfg,
        [
            f"model.pretrained={tmp_path / 'plain' / 'latest.pth'}",
            "model.freeze_image_stage=true",
            f"model.feature_cache_dir={tmp_path / 'features'}",
        ],
    )
    Trainer(frozen, tmp_path / "w", progress=False).run()
    full = evaluate(tmp_path / "w" / "latest.pth", out_dir=tmp_path / "full", progress=False)
    trained = len(list((tmp_path / "features").rglob("*.pt")))  # the training samples the two iterations saw
    first = evaluate(tmp_path / "w" / "latest.pth", out_dir=tmp_path / "first", progress=False, stored_features=True)
    added = len(list((tmp_path / "features").rglob("*.pt"))) - trained
    assert trained > 0 and added == full["provenance"]["samples"]  # every validation sample, once
    again = evaluate(tmp_path / "w" / "latest.pth", out_dir=tmp_path / "again", progress=False, stored_features=True)
    results = [
        json.loads((tmp_path / d / "results_nusc.json").read_text())["results"] for d in ("full", "first", "again")
    ]
    assert results[0] == results[1] == results[2]  # written, then read back: the same detections as the full pass
    assert full["row"]["FPS"] > 0 and all(r["row"]["FPS"] != r["row"]["FPS"] for r in (first, again))  # nan
    assert "FPS not measured" in again["provenance"]["image_stage"] and "image_stage" not in full["provenance"]


def test_checkpoints_are_written_once_pruned_and_a_full_disk_is_a_clear_error(nuscenes_world, tmp_path, monkeypatch):
    cfg = tiny(
        nuscenes_world, "nuscenes", "train.max_iters=5", "train.checkpoint_interval=1", "train.keep_checkpoints=2"
    )
    work = tmp_path / "w"
    trainer = Trainer(cfg, work, progress=False)
    trainer.run()
    assert sorted(p.name for p in work.glob("*.pth")) == ["iter_0000004.pth", "iter_0000005.pth", "latest.pth"]
    assert os.path.samefile(work / "latest.pth", work / "iter_0000005.pth")  # one copy on disk, not two
    assert int(load_checkpoint(work / "latest.pth")["iteration"]) == 5

    def disk_full(*args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 77109952 vs 77109844")

    monkeypatch.setattr(torch, "save", disk_full)
    with pytest.raises(CheckpointError, match=r"latest\.pth: could not write the checkpoint .* MiB free .* untouched"):
        trainer.save(periodic=False)
    assert int(load_checkpoint(work / "latest.pth")["iteration"]) == 5
    assert not list(work.glob(".*.tmp"))


def test_interleaved_streams_read_the_memory_their_own_scene_left(tmp_path, monkeypatch):
    """train.stream_scenes (ours): with several scenes streamed at once, a frame reads the memory of its own
    scene's previous frame when that frame was trained before it in this epoch, else none (a scene start,
    or the random start frame of its scene)."""
    from smv2d.data.synth.generate import generate
    from smv2d.data.synth.world import WorldConfig

    world = generate(
        "nuscenes",
        tmp_path / "world",
        WorldConfig(scenes=4, frames=4, image_size=(192, 96), objects_per_scene=12, val_fraction=0.25),
        progress=False,
    )
    cfg = tiny(world, "nuscenes", "train.mode=stream", "train.stream_scenes=3", "train.max_iters=24")
    trainer = Trainer(cfg, tmp_path / "w", progress=False)
    assert not trainer.needs_previous, "streaming runs no previous frame again"
    seen, choose = [], trainer._memory_for

    def spy(batch):
        memory = choose(batch)
        seen.append(
            (
                trainer.iteration // trainer.iters_per_epoch,
                batch["current"]["scene"][0],
                int(batch["index_in_scene"][0]),
                float(batch["current"]["timestamp"][0]),
                memory[0],
            )
        )
        return memory

    monkeypatch.setattr(trainer, "_memory_for", spy)
    trainer.run()
    assert trainer.iters_per_epoch == 12 and len({s for _, s, *_ in seen[:3]}) == 3
    trained = {}
    for epoch, scene, index, timestamp, memory in seen:
        before = trained.get((epoch, scene, index - 1))
        if before is None:
            assert memory is None
        else:
            assert memory is not None and memory.scene == scene and memory.timestamp == before
        trained[(epoch, scene, index)] = timestamp
    assert sum(m is not None for *_, m in seen) >= 12, "most frames read a memory"
