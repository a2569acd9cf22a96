"""`smv2d bench`: the probes measure what they say (a known allocation, a known plane), and a tiny run writes
a report with every section and finite numbers. Timings are never asserted (the benchmark itself does that)."""

import math

import pandas as pd
import pytest
import torch

from smv2d.bench.dense_stereo import DensePlaneSweep, dense_bins, plane_depths
from smv2d.bench.run import bench, fixed_proposals, parse_compare
from smv2d.bench.timing import ModuleTimer, peak_allocated_mb, spread
from smv2d.cli.app import main
from smv2d.config import PRESETS, apply_overrides
from smv2d.errors import ConfigError

TINY = [
    "model.fpn_channels=32",
    "model.embed_dims=32",
    "model.num_heads=2",
    "model.ffn_dims=64",
    "model.decoder_layers=1",
    "model.pe_depth_bins=8",
    "data.image_size=128x64",
]


def test_cpu_peak_memory_sees_a_known_allocation():
    def fn():
        a = torch.ones(25, 2**20)  # 100 MiB
        b = torch.ones(5, 2**20)  # 20 MiB while a lives
        del a
        c = torch.ones(10, 2**20)  # 40 MiB after a is gone
        return b.sum() + c.sum()

    assert peak_allocated_mb(fn, torch.device("cpu")) == pytest.approx(120, abs=1)


def test_module_timer_sums_calls_per_frame_and_restores():
    class Box:
        def work(self, x):
            return x + 1

    box, timer = Box(), ModuleTimer(torch.device("cpu"))
    timer.wrap(box, "work", "work")
    box.work(1)  # outside a frame: not recorded
    for _ in range(3):
        with timer.frame():
            box.work(1), box.work(2)
    assert len(timer.frames) == 3 and timer.summary()["work"]["n"] == 3
    timer.restore()
    assert "work" not in vars(box)
    s = spread([0.001, 0.002, 0.003])
    assert s["median_ms"] == pytest.approx(2.0) and s["min_ms"] == pytest.approx(1.0)


def test_dense_bins_match_rtsms_relative_resolution():
    bins = dense_bins(1.2, 8)
    ratio = 1.2 ** (2 / 7)
    d = plane_depths(bins, 1.0, 61.0)
    assert bins == 80 and d[0] == pytest.approx(1.0) and d[-1] == pytest.approx(61.0)
    assert (d[1:] / d[:-1]).max() <= ratio + 1e-6  # at least as fine as RTSM's hypotheses


def test_dense_plane_sweep_finds_the_plane_of_a_known_shift():
    """A camera moved 1 m sideways sees a fronto-parallel plane at 10 m shifted by f * 1 / 10 pixels."""
    torch.manual_seed(0)
    C, h, w, f = 16, 12, 48, 40.0
    current = torch.randn(1, C, h, w)
    previous = torch.roll(current, shifts=4, dims=-1)  # previous(u) = current(u - 4), 4 = f * 1 m / 10 m
    K = torch.eye(4)[None].clone()
    K[0, 0, 0] = K[0, 1, 1] = f
    K[0, 0, 2], K[0, 1, 2] = w / 2, h / 2
    E = torch.eye(4)
    E[0, 3] = -1.0  # camera frame = ego frame here; the camera moved +1 m along x from t-1 to t
    sweep = DensePlaneSweep(dense_bins(1.2, 8))
    cost = sweep.cost_volume(current, previous, K, torch.eye(4)[None], E)
    best = sweep.depths()[cost[0, :, :, 8:-8].argmax(dim=0)]
    assert ((best / 10.0 - 1).abs() < 0.06).float().mean() > 0.95
    assert sweep(current, previous, K, torch.eye(4)[None], E).shape == (1, h, w)


def test_fixed_proposals_are_inside_the_image_and_split_over_views():
    select = fixed_proposals((128, 64), 6, 40)
    out = select([{"boxes": torch.zeros(0, 4)}], None, None)
    boxes = torch.cat([p["boxes"] for p in out])
    assert len(out) == 6 and len(boxes) == 40 and sorted(len(p["boxes"]) for p in out) == [6, 6, 7, 7, 7, 7]
    assert (boxes[:, 0] >= 0).all() and (boxes[:, 2] <= 128).all() and (boxes[:, 3] <= 64).all()
    assert (boxes[:, 2:] > boxes[:, :2]).all()


def test_memoised_image_stage_runs_the_backbone_once_per_batch(nuscenes_world):
    from smv2d.bench.run import memoise_image_stage
    from smv2d.data.loader import TorchDataset, collate
    from smv2d.data.nuscenes_dataset import NuScenesDataset
    from smv2d.data.synth.nuscenes_writer import VERSION
    from smv2d.model.build import build_model

    cfg = apply_overrides(PRESETS["synth-cpu"], TINY)
    model = build_model(cfg).eval()
    ds = TorchDataset(NuScenesDataset(nuscenes_world, VERSION, "synth_train"), cfg.data.image_size)
    b0, b1 = collate([ds[0]]), collate([ds[1]])
    calls = []
    body = model.backbone.body.forward
    model.backbone.body.forward = lambda x: calls.append(1) or body(x)
    undo = memoise_image_stage(model)
    with torch.no_grad():
        first = model(b0, None)["detections"][0]
        model(b1, None), model(b0, None), model(b1, None)
        again = model(b0, None)["detections"][0]
    assert len(calls) == 2 and torch.equal(torch.as_tensor(first.scores), torch.as_tensor(again.scores))
    undo()
    with torch.no_grad():
        model(b0, None)
    assert len(calls) == 3


def test_compare_accepts_presets_and_overrides_and_names_bad_ones():
    base = PRESETS["synth-cpu"]
    (n1, c1), (n2, c2) = parse_compare(base, ["model.query=mono+model.fusion=avg", "stereomv2d-t-r50"])
    assert c1.model.query == "mono" and c1.model.fusion == "avg" and c2.model.decoder_frames == "T"
    assert c2.data == base.data
    with pytest.raises(ConfigError, match="--compare 'nope'.*unknown preset"):
        parse_compare(base, ["nope"])


def test_a_tiny_bench_writes_every_section(tmp_path, monkeypatch, capsys):
    import smv2d.bench.run as run

    # the scaling and cost-volume sections at small sizes (the same code; the benchmark's sizes are the constants')
    monkeypatch.setattr(run, "SCALING_ROIS", (12, 24, 48))
    monkeypatch.setattr(run, "SCALING_DEPTHS", (4, 8))
    monkeypatch.setattr(run, "SWEEP_SIZES", ((256, 96),))
    monkeypatch.setattr(run, "SWEEP_ROIS", (24, 60))
    cfg = apply_overrides(PRESETS["synth-cpu"], TINY)
    result = bench(
        cfg,
        "cpu",
        iters=2,
        warmup=1,
        rois=24,
        compare=["model.fusion=avg"],
        out_dir=tmp_path,
        progress=False,
        log=lambda m: None,
    )
    r = result["ratios"]
    for key in (
        "fps_full",
        "fps_3d",
        "stereo_overhead_3d",
        "stereo_share_3d",
        "stereo_share_train_memory",
        "centre_vs_roi_time",
        "centre_vs_roi_train_memory",
    ):
        assert math.isfinite(r[key]), key
    assert r["fps_3d"] > r["fps_full"] > 0
    assert list(result["variants"]) == ["synth-cpu", "MV2D (query=mono)", "RoI-centre stereo", "model.fusion=avg"]
    mem = result["memory"]["synth-cpu"]
    assert mem["train_step_mb"] > mem["inference_mb"] > 0
    assert [row["rois"] for row in result["scaling_rois"]] == [12, 24, 48]
    assert [row["D"] for row in result["scaling_depths"]] == [4, 8]
    assert math.isnan(result["memory"]["MV2D (query=mono)"]["inference_mb"])
    assert {(row["image_size"], row["stride"], row["rois"]) for row in result["sweep"]} == {
        ("256x96", s, m) for s in run.SWEEP_STRIDES for m in (24, 60)
    }
    md = (tmp_path / "bench.md").read_text()
    for section in (
        "## Provenance",
        "## Headline",
        "## Per-module latency",
        "## Peak memory",
        "against the number of RoIs",
        "against D",
        "dense plane sweep",
        "80 depth planes",
    ):
        assert section in md, section
    assert "stereo overhead" in md and "(paper, quoted)" in md
    csv = pd.read_csv(tmp_path / "bench.csv")
    assert {"latency", "memory", "scaling_rois", "scaling_depths", "cost_volume", "ratio"} <= set(csv["section"])
    assert (tmp_path / "figures" / "bench_scaling.png").stat().st_size > 10_000
    # the patched module-level functions are restored
    import torchvision.ops

    import smv2d.model.detector2d as detector2d
    import smv2d.model.roi_features as roi_features
    import smv2d.model.stereomv2d as stereomv2d
    from smv2d.model.head import postprocess

    assert stereomv2d.select_proposals is detector2d.select_proposals and stereomv2d.postprocess is postprocess
    assert roi_features.roi_align is torchvision.ops.roi_align


def test_cli_bench_rejects_bad_arguments(capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", "synth-cpu", "--iters", "0"])
    assert e.value.code == 1 and "--iters must be >= 1" in capsys.readouterr().err


def test_train_step_profile_splits_the_iteration_and_compares(nuscenes_world, tmp_path):
    import json

    from smv2d.bench.train_step import PHASES, profile_train_step, write_train_profile

    cfg = apply_overrides(
        PRESETS["synth-cpu"],
        [
            *TINY,
            "data.dataset=nuscenes",
            "data.version=v1.0-synth",
            f"data.dataroot={nuscenes_world}",
            "model.max_proposals_per_view=10",
        ],
    )
    result = profile_train_step(cfg, iters=2, warmup=1, profile_iters=1, top=5, log=lambda m: None)
    phases = result["phases"]
    assert set(phases) == {*PHASES, "iteration"} and all(phases[p]["mean_ms"] > 0 for p in PHASES)
    assert sum(phases[p]["mean_ms"] for p in PHASES) == pytest.approx(phases["iteration"]["mean_ms"], rel=1e-6)
    assert len(result["operators"]) == 5 and result["operators"][0]["self CPU ms / it"] > 0
    files = write_train_profile(result, tmp_path / "a")
    baseline = json.loads(files["json"].read_text())
    baseline["phases"] = {p: {k: 2 * v for k, v in m.items()} for p, m in baseline["phases"].items()}
    baseline["it_per_s"] /= 2
    md = write_train_profile(result, tmp_path / "b", baseline)["md"].read_text()
    assert (
        "speed-up (mean)" in md and "Speed-up of the whole iteration: 2.00x" in md and "Top operators, baseline" in md
    )
    assert (tmp_path / "b" / "train_profile_phases.csv").exists()
