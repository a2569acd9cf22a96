"""The scripts under scripts/ (docs/scripts.md lists them): each one's own computation on tiny, hand-made or
tiny-world inputs (deterministic, seconds), and its report where it writes one. The GPU check has its own file
(tests/test_gpu_check.py)."""

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from smv2d.data.classes import CLASS_INDEX

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"


def load_script(name: str):
    """scripts/<name>.py as a module (the scripts are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_script_has_a_test_and_a_line_in_docs_scripts():
    """docs/scripts.md names every script, and this file (or test_gpu_check.py for the shell script) loads it."""
    docs = (ROOT / "docs" / "scripts.md").read_text()
    tests = Path(__file__).read_text() + (ROOT / "tests" / "test_gpu_check.py").read_text()
    for script in sorted(p.name for p in SCRIPTS.iterdir() if p.suffix in (".py", ".sh")):
        assert f"scripts/{script}" in docs, script
        assert f'load_script("{Path(script).stem}")' in tests or f'"{script}"' in tests, script


def test_orientation_probe_fits_a_separable_direction_and_not_noise():
    """scripts/orientation_probe.py's logistic probe: near-perfect on a feature that carries the label, near the
    base rate on one that does not (fitted on one half, scored on the other)."""
    import torch

    probe = load_script("orientation_probe")
    g = torch.Generator().manual_seed(0)
    y = torch.rand(400, generator=g) > 0.5
    noise = torch.randn(400, 8, generator=g)
    informative = noise.clone()
    informative[:, 3] += torch.where(y, 2.0, -2.0)
    for x, lo, hi in ((informative, 0.9, 1.0), (noise, 0.35, 0.65)):
        _, p_val = probe.fit_probe(x[:200], y[:200], x[200:])
        accuracy = float(((p_val > 0.5) == y[200:]).float().mean())
        assert lo <= accuracy <= hi
    assert float(probe.heading_error(torch.tensor([3.0]), torch.tensor([-3.0]))) == pytest.approx(2 * math.pi - 6.0)


def test_seed_noise_takes_a_group_from_an_earlier_report_and_names_what_is_wrong(tmp_path):
    """scripts/seed_noise.py --from-csv: a group's rows of an earlier per-run csv, marked with their source; a
    missing file, a foreign csv or an absent group stop with the path and what would be valid."""
    import pandas as pd

    script = load_script("seed_noise")
    earlier = tmp_path / "earlier.csv"
    pd.DataFrame(
        {
            "group": ["mixed", "mono", "mono"],
            "run": ["a", "b", "c"],
            "seed": [0, 0, 1],
            "mAP": [0.2, 0.18, 0.17],
            "NDS": [0.23, 0.21, 0.2],
            "AP/car": [0.1, 0.2, 0.3],
        }
    ).to_csv(earlier, index=False)
    rows = script.rows_from_csv("mono", earlier)
    assert [r["seed"] for r in rows] == [0, 1] and [r["mAP"] for r in rows] == [0.18, 0.17]
    assert rows[0]["run"] == f"b (from {earlier})" and rows[1]["AP/car"] == 0.3
    with pytest.raises(SystemExit, match="no rows of group 'stereo' \\(it has mixed, mono\\)"):
        script.rows_from_csv("stereo", earlier)
    with pytest.raises(SystemExit, match="no such file"):
        script.rows_from_csv("mono", tmp_path / "absent.csv")
    pd.DataFrame({"group": ["mono"]}).to_csv(tmp_path / "foreign.csv", index=False)
    with pytest.raises(SystemExit, match="not a seed_noise csv \\(no column NDS, mAP, run, seed\\)"):
        script.rows_from_csv("mono", tmp_path / "foreign.csv")


def test_subset_depth_compares_mixed_with_mono_on_the_same_rois_and_refuses_other_rois(tmp_path):
    """scripts/subset_depth.py: each subset of a mixed run's RoIs (by its own history flags) against the mono runs'
    errors on the very same RoIs; runs whose RoIs differ are refused."""
    import pandas as pd

    module = load_script("subset_depth")
    base = {
        "sample": [0, 0, 1, 1],
        "camera": [0, 1, 0, 1],
        "identity": [1, 2, 1, 3],
        "gt_depth": [10.0, 20.0, 10.0, 30.0],
        "moving": [False, True, False, False],
    }
    mono = pd.DataFrame({**base, "depth_mono": [12.0, 21.0, 11.0, 33.0], "depth_final": [11.0, 20.5, 11.0, 32.0]})
    mixed = pd.DataFrame(
        {
            **base,
            "depth_mono": [13.0, 22.0, 11.0, 34.0],
            "depth_final": [10.2, 22.0, 10.4, 33.0],
            "history": [True, True, True, None],
            "in_previous": [True, True, True, False],
        }
    )
    table = module.table([mono], {"mixed": [mixed]}).set_index("subset")
    static = table.loc["stereo reference, static"]
    assert static["RoIs (mean over runs)"] == 2
    assert static["median final (group)"] == pytest.approx(0.3) and static[
        "median final, mono queries"
    ] == pytest.approx(1.0)
    assert table.loc["stereo reference, moving", "median final (group)"] == pytest.approx(2.0)
    new = table.loc["new objects"]
    assert new["RoIs (mean over runs)"] == 1 and new["median mono prior (group)"] == pytest.approx(4.0)
    with pytest.raises(SystemExit, match="not those of the first run"):
        module.aligned(mono, mixed.assign(gt_depth=[10.0, 20.0, 10.0, 31.0]), "other")


def test_gate_selector_bound_finds_the_camera_whose_sweep_is_right(tmp_path):
    """scripts/gate_selector_bound.py: the stereo depth right in camera 1 and wrong in camera 0, every other input
    alike: a selector that reads the camera fuses to about the right depth, one that does not cannot."""
    import numpy as np
    import pandas as pd

    module = load_script("gate_selector_bound")
    rng = np.random.default_rng(0)
    n = 400
    camera = np.arange(n) % 2
    gt = rng.uniform(5.0, 40.0, n)
    f = 1.0 + rng.normal(0.0, 0.02, n)
    # the same stereo / mono ratio in both cameras: camera 0's mono prior is right, camera 1's sweep is
    mono = np.where(camera == 1, 1.2 * gt * f, gt * f)
    stereo = np.where(camera == 1, gt * f, gt * f / 1.2)
    df = pd.DataFrame(
        {
            "sample": np.arange(n) // 2,
            "camera": camera,
            "gt_depth": gt,
            "depth_mono": mono,
            "depth_stereo": stereo,
            "depth_fused": 0.5 * (mono + stereo),
            "window_lo": 0.5 * gt,
            "window_hi": 2.0 * gt,
            "dummy_mass": 0.1,
            "moving_prob": 0.2,
            "parallax": 3.0,
            "history": True,
        }
    )
    table = module.table({"run": df}).set_index(["run", "fusion"])
    with_camera = table.loc[("run", "selector: + camera"), "median all"]
    without = table.loc[("run", "selector: gate"), "median all"]
    assert with_camera < 0.5 * without
    assert table.loc[("mean over runs", "selector: + camera"), "median all"] == with_camera
    with pytest.raises(SystemExit, match="no column parallax"):
        (tmp_path / "eval_synth_val").mkdir()
        df.drop(columns="parallax").to_csv(tmp_path / "eval_synth_val" / "diagnostics.csv", index=False)
        module.load(tmp_path, "synth_val")


# -- import_graph.py -----------------------------------------------------------------------------------------------


def _package(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / "pkg" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root / "pkg"


def test_import_graph_finds_a_cycle_through_a_function_level_import_and_skips_type_checking(tmp_path, capsys):
    module = load_script("import_graph")
    pkg = _package(
        tmp_path,
        {
            "__init__.py": "",
            "a/__init__.py": "",
            "b/__init__.py": "",
            "c/__init__.py": "",
            "a/run.py": "from pkg.b.fmt import write\n",
            "b/fmt.py": "def write():\n    from ..a.run import MODULES  # lazy, relative: still an edge\n",
            "c/types.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.a.run import X\n",
            "a/uses_c.py": "import pkg.c.types\n",
        },
    )
    graph = module.build_graph(pkg, "pkg")
    assert graph["pkg.a.run"] == {"pkg.b.fmt": "pkg/a/run.py:1"} and "pkg.a.run" in graph["pkg.b.fmt"]
    assert graph["pkg.c.types"] == {}  # annotations only: no runtime edge, so a -> c is no cycle
    assert module.cycles(graph) == [["pkg.a.run", "pkg.b.fmt", "pkg.a.run"]]
    assert module.all_cycles(module.package_graph(graph, "pkg")) == [["pkg.a", "pkg.b", "pkg.a"]]
    assert module.main(["--root", str(pkg)]) == 1
    out = capsys.readouterr().out
    assert "pkg.b.fmt -> pkg.a.run  (pkg/b/fmt.py:2)" in out and "1 import cycle(s) between sub-packages" in out


def test_smv2d_has_no_module_cycle_and_its_report_layer_imports_no_computing_layer():
    """Issue 40, point 6: report/ only formats (it imports no bench/, engine/ or ablation/ module at run time)."""
    module = load_script("import_graph")
    graph = module.build_graph(ROOT / "smv2d", "smv2d")
    assert module.cycles(graph) == []
    report = {
        dst: where for src, edges in graph.items() if src.startswith("smv2d.report") for dst, where in edges.items()
    }
    computing = {
        dst: where
        for dst, where in report.items()
        if dst.startswith(("smv2d.bench", "smv2d.engine", "smv2d.ablation", "smv2d.model", "smv2d.data"))
    }
    assert computing == {}


# -- moving_cue_ceiling.py -----------------------------------------------------------------------------------------


def test_moving_cue_ceiling_reads_a_cue_that_decides_and_none_that_does_not():
    module = load_script("moving_cue_ceiling")
    from smv2d.data.synth.world import WorldConfig

    rows = module.objects(WorldConfig(scenes=2, frames=3, objects_per_scene=12, seed=0))
    assert rows.shape[1] == 5 and len(rows) > 0 and set(np.unique(rows[:, 4])) <= {0.0, 1.0}
    assert (np.abs(rows[:, 2]) <= module.RANGE_M).all()  # the lateral offset of an object within range
    # hand-made rows: class 1 always moves, class 0 never; the validation rows are scored on the training counts
    n = 200
    cls = np.arange(n) % 2
    made = np.stack([np.zeros(n), cls, np.zeros(n), np.ones(n), cls], 1).astype(float)
    val = np.arange(n) >= n // 2
    assert module.ceiling_auc(made, val, 0.0) == pytest.approx(1.0)
    made[:, 4] = (np.arange(n) // 2) % 2  # moving independent of class, offset and facing
    assert module.ceiling_auc(made, val, 0.0) == pytest.approx(0.5)


# -- moving_head_report.py -----------------------------------------------------------------------------------------


def _eval_folder(path: Path, map_: float, stereo: float, moving_stereo: float) -> Path:
    path.mkdir(parents=True)
    pd.DataFrame([{"mAP": map_, "NDS": 0.3, "trained_at_commit": "abc", "commit": "def"}]).to_csv(
        path / "metrics.csv", index=False
    )
    diag = {
        "depth_errors_m": [
            {"subset": "correct history", "RoIs": 40, "median stereo": stereo, "median mono": 2.0},
            {"subset": "correct history, static", "RoIs": 30, "median stereo": stereo, "median mono": 2.0},
            {"subset": "correct history, moving", "RoIs": 10, "median stereo": moving_stereo, "median mono": 2.0},
        ],
        "moving_head": {"auc_moving": 0.9},
        "branch": {"correct_match_history_rate": 0.8},
    }
    (path / "metrics_summary.json").write_text(json.dumps({"diagnostics": diag}))
    return path


def test_moving_head_report_tabulates_the_ratios_and_names_its_command(tmp_path, capsys):
    module = load_script("moving_head_report")
    a = _eval_folder(tmp_path / "a", 0.2, 1.0, 3.0)
    b = _eval_folder(tmp_path / "b", 0.25, 1.2, 2.0)
    argv = ["--out", "mh", "--report-dir", str(tmp_path / "reports"), "--row", f"base={a}", "--row", f"head={b}"]
    module.main(argv)
    table = pd.read_csv(tmp_path / "reports" / "mh.csv").set_index("run")
    assert table.loc["base", "mAP"] == pytest.approx(20.0) and table.loc["base", "moving"] == pytest.approx(1.5)
    assert table.loc["head", "stereo / mono, correct history"] == pytest.approx(0.6)
    assert table.loc["head", "head AUC"] == pytest.approx(0.9) and table.loc["base", "trained at"] == "abc"
    md = (tmp_path / "reports" / "mh.md").read_text()
    assert "python scripts/moving_head_report.py --out mh" in md and "| head " in md
    with pytest.raises(SystemExit, match="not an smv2d eval folder"):
        (tmp_path / "empty").mkdir()
        module.main(["--row", f"x={tmp_path / 'empty'}", "--report-dir", str(tmp_path / "reports")])


# -- orientation_pixel_probe.py ------------------------------------------------------------------------------------


def test_orientation_pixel_probe_runs_on_the_tiny_world_and_replaces_its_own_block(
    nuscenes_world, tmp_path, monkeypatch
):
    monkeypatch.syspath_prepend(str(SCRIPTS))  # it imports its sibling orientation_probe
    module = load_script("orientation_pixel_probe")
    sets = [
        "data.dataset=nuscenes",
        "data.version=v1.0-synth",
        f"data.dataroot={nuscenes_world}",
        "data.image_size=192x96",
    ]
    argv = [
        *(a for s in sets for a in ("--set", s)),
        "--crop",
        "8",
        "--min-px",
        "4",
        "--epochs",
        "1",
        "--max-frames",
        "2",
        "--report-dir",
        str(tmp_path),
    ]
    assert module.main(argv) == 0
    assert module.main(argv) == 0  # a rerun of the same setting replaces its rows
    frame = pd.read_csv(tmp_path / "orientation_pixels.csv")
    assert set(frame["split"]) == {"train", "val"} and (frame["crop"] == 8).all()
    assert frame.duplicated(["split", "class"]).sum() == 0 and (frame["crops"] > 0).all()
    assert 0.0 <= frame.loc[frame["class"] == "all", "front / back accuracy"].min() <= 1.0
    runs = pd.read_csv(tmp_path / "orientation_pixels_runs.csv")
    assert len(runs) == 1 and runs["command"].iloc[0].startswith("python scripts/orientation_pixel_probe.py --set")
    assert "## Probe" in (tmp_path / "orientation_pixels.md").read_text()


# -- two_view_bound.py ---------------------------------------------------------------------------------------------


def _two_view_run(world: Path, run: Path) -> None:
    """A run folder as `smv2d eval` leaves it, with diagnostics made from the GT: every GT object in front of
    camera 0 of every non-first frame, with a history, the mono prior 20 % long, the stereo depth exact at rest
    and off by up to 40 % on moving objects."""
    from smv2d.config import PRESETS, apply_overrides, to_toml
    from smv2d.data.factory import build_dataset
    from smv2d.geometry import invert_se3, transform_points
    from smv2d.model.supervision import identity_hash

    cfg = apply_overrides(
        PRESETS["synth-cpu"], ["data.dataset=nuscenes", "data.version=v1.0-synth", f"data.dataroot={world}"]
    )
    (run / "eval").mkdir(parents=True)
    (run / "config.toml").write_text(to_toml(cfg))
    ds = build_dataset(cfg.data, cfg.data.val_split, progress=False)
    rng = np.random.default_rng(0)
    rows = []
    for i, (_, key) in enumerate(ds.entries):
        if ds.index_in_scene(i) == 0:
            continue
        frame = ds.frame(key)
        gt = ds.ground_truth(key, frame)
        cam = transform_points(invert_se3(frame.cameras[0].cam_to_ego), np.asarray(gt.centers))
        for token, xyz, v in zip(gt.instance_ids, cam, np.asarray(gt.velocities)):
            if xyz[2] > 1.0:
                d, moving = float(xyz[2]), bool(np.hypot(*v) > 0.5)
                rows.append(
                    {
                        "sample": i,
                        "camera": 0,
                        "identity": identity_hash(token),
                        "gt_depth": d,
                        "depth_mono": 1.2 * d,
                        "depth_stereo": d * rng.uniform(0.7, 1.4) if moving else d,
                        "history": True,
                        "correct_match": True,
                        "moving": moving,
                        "window_lo": d * rng.uniform(0.4, 0.9),
                        "window_hi": d * rng.uniform(1.2, 2.5),
                    }
                )
    pd.DataFrame(rows).to_csv(run / "eval" / "diagnostics.csv", index=False)
    pd.DataFrame(
        [
            {
                "dataset": "synth",
                "split": "synth_val",
                "preset": "synth-cpu",
                "detector": "oracle",
                "trained_at_commit": "abc",
            }
        ]
    ).to_csv(run / "eval" / "metrics.csv", index=False)


def test_two_view_bound_is_exact_on_static_objects_and_writes_its_report(nuscenes_world, tmp_path):
    module = load_script("two_view_bound")
    _two_view_run(nuscenes_world, tmp_path / "run")
    assert module.main(["--runs", f"tiny={tmp_path / 'run'}", "--report-dir", str(tmp_path / "reports")]) == 0
    table = pd.read_csv(tmp_path / "reports" / "two_view_bound.csv").iloc[0]
    assert table["RoIs (correct history)"] > 0 and 0 < table["moving share"] < 1
    assert table["median two_view static (m)"] < 0.1  # the ideal sweep is exact at rest (its depth grid: 0.24 %)
    assert table["median mono static (m)"] > 10 * table["median two_view static (m)"]
    assert table["median stereo static (m)"] == 0.0 and table["median stereo moving (m)"] > 0
    assert table["static, GT inside: slope of stereo on GT position"] == pytest.approx(1.0)
    md = (tmp_path / "reports" / "two_view_bound.md").read_text()
    assert "python scripts/two_view_bound.py --runs" in md and "## Headline" in md
    assert (tmp_path / "reports" / "figures" / "two_view_bound.png").stat().st_size > 10_000
    assert module.main(["--runs", f"none={tmp_path}", "--report-dir", str(tmp_path / "reports")]) == 2


# -- velocity_oracle.py --------------------------------------------------------------------------------------------


def test_velocity_oracle_swaps_only_the_velocity_and_writes_its_report(tmp_path, monkeypatch, capsys):
    module = load_script("velocity_oracle")
    variants = module.variants()
    assert list(variants)[:4] == [
        "predicted velocity (as trained)",
        "static world (the paper's warp)",
        "tracker's velocity",
        "GT velocity (oracle)",
    ]
    assert variants["predicted velocity (as trained)"] == [] and len(variants) == 4 + len(module.NOISES)
    assert all(
        o.startswith(("model.motion_velocity=", "model.motion_compensation=", "model.oracle_velocity_noise="))
        for ov in variants.values()
        for o in ov
    )
    from smv2d.config import PRESETS, apply_overrides

    for overrides in variants.values():  # every variant is a valid test-time config
        apply_overrides(PRESETS["synth-cpu-stereo"], overrides)
    assert module.main(["--checkpoint", str(tmp_path / "absent.pth")]) == 2
    (tmp_path / "ckpt.pth").write_bytes(b"")
    calls = []

    def fake_run_variants(checkpoint, given, work_dir, progress=True):  # the evaluations are smv2d eval's
        calls.append((checkpoint, dict(given)))
        ratios = [0.9, 1.1, 1.0, 0.6, 0.62, 0.65, 0.7, 0.8]
        frame = pd.DataFrame(
            [
                {
                    "variant": k,
                    "mAP": 0.2,
                    "NDS": 0.3,
                    "stereo / mono history": r,
                    "stereo / mono static": r,
                    "stereo / mono moving": r + 0.2,
                }
                for k, r in zip(given, ratios)
            ]
        )
        return frame, {"commit": "abc", "dataset": "synth", "preset": "synth-cpu-stereo"}

    import smv2d.ablation.variants

    monkeypatch.setattr(smv2d.ablation.variants, "run_variants", fake_run_variants)
    assert module.main(["--checkpoint", str(tmp_path / "ckpt.pth"), "--report-dir", str(tmp_path / "r")]) == 0
    assert calls == [(tmp_path / "ckpt.pth", variants)]
    md = (tmp_path / "r" / "velocity_oracle.md").read_text()
    assert f"python scripts/velocity_oracle.py --checkpoint {tmp_path / 'ckpt.pth'}" in md
    assert "| GT velocity (oracle) " in md and "figures/velocity_oracle.png" in md
    assert (tmp_path / "r" / "figures" / "velocity_oracle.png").stat().st_size > 10_000


def test_joint_training_links_measures_the_gradient_shares_and_the_proposals(nuscenes_world, tmp_path):
    """scripts/joint_training_links.py on a tiny learned-detector run: a row per measured iteration (the first after
    the detector's pretraining), finite gradient norms, the 2D losses reach no 3D-stage parameter, and the proposals
    counted per view."""
    from test_engine import tiny

    from smv2d.config import dump

    links = load_script("joint_training_links")
    cfg = tiny(nuscenes_world, "nuscenes", "model.detector=faster_rcnn", "train.detector_pretrain_iters=1")
    dump(cfg, tmp_path / "cfg.toml")
    links.main([str(tmp_path / "cfg.toml"), "--iters", "3", "--every", "1", "--report-dir", str(tmp_path)])
    table = pd.read_csv(tmp_path / "joint_training_links.csv")
    assert table["iteration"].tolist() == [1, 2]  # iteration 0 trains the detector alone
    assert (table["grad_2d_3d"] == 0).all() and (table["grad_3d_detector2d"] == 0).all()
    assert (table["grad_2d_backbone"] > 0).all() and (table["grad_3d_backbone"] > 0).all()
    assert (table["proposals_per_view"] >= table["gt_added_per_view"]).all()
    assert "joint_training_links.py" in (tmp_path / "joint_training_links.md").read_text()


def test_proposals_report_puts_learned_beside_oracle_with_their_ratio(tmp_path, capsys):
    """scripts/proposals_report.py: the three mAP rows named as issue 41 asks, the ratio computed, the 2D recall read;
    two folders of different checkpoints are refused."""
    report = load_script("proposals_report")

    def folder(name, mAP, detector, checkpoint="w/latest.pth"):
        d = tmp_path / name
        d.mkdir()
        two_d = {"proposals": {"class-agnostic": {">=16": {"recall50": 0.9}}, "class-aware": {">=16": {"AP50": 0.7}}}}
        depth = [{"subset": "correct history", "median mono": 2.0, "median stereo": 1.5}]
        summary = {
            "mean_ap": mAP,
            "nd_score": mAP + 0.05,
            "detection_2d": two_d,
            "diagnostics": {"depth_errors_m": depth},
        }
        (d / "metrics_summary.json").write_text(json.dumps(summary))
        pd.DataFrame([{"dataset": "synth", "detector": detector, "checkpoint": checkpoint}]).to_csv(d / "metrics.csv")
        return d

    learned, oracle = folder("learned", 0.15, "faster_rcnn"), folder("oracle", 0.2, "oracle")
    paper = folder("paper", 0.1, "faster_rcnn")
    report.main(
        ["--learned", str(learned), "--oracle", str(oracle), "--also", f"3d={paper}", "--report-dir", str(tmp_path)]
    )
    table = pd.read_csv(tmp_path / "learned_vs_oracle.csv").set_index("metric")["value"]
    assert table["learned / oracle mAP (3d)"] == pytest.approx(0.5)
    assert table["mAP (learned proposals)"] == 0.15 and table["mAP (oracle proposals)"] == 0.2
    assert table["learned / oracle mAP"] == pytest.approx(0.75)
    assert table["stereo / mono median depth error (correct history) (learned proposals)"] == pytest.approx(0.75)
    other = folder("other", 0.2, "oracle", checkpoint="x/latest.pth")
    with pytest.raises(SystemExit, match="different checkpoints"):
        report.main(["--learned", str(learned), "--oracle", str(other), "--report-dir", str(tmp_path)])


def test_velocity_bound_filters_a_track_better_than_two_frames_and_tabulates_every_estimator():
    """scripts/velocity_bound.py on a hand-made scene: a car at 4 m/s and a static barrier, their boxes' centres
    noisy; the per-sample matching keeps the boxes within 2 m, the filter beats the two-frame displacement on the
    car, and every estimator is scored on the same boxes."""
    vb = load_script("velocity_bound")
    rng = np.random.default_rng(0)
    gt, results = [], {}
    for k in range(10):
        token, t = f"s{k}", 0.5 * k
        objects = [("car-1", "car", 4.0 * t, 0.0, 4.0), ("barrier-1", "barrier", 10.0, 5.0, 0.0)]
        results[token] = []
        for instance, name, x, y, vx in objects:
            gt.append(dict(sample=token, scene="a", t=t, instance=instance, name=name, x=x, y=y, gt_vx=vx, gt_vy=0.0))
            px, py = x + rng.normal(0, 0.3), y + rng.normal(0, 0.3)
            results[token].append(
                {"translation": [px, py, 0.0], "velocity": [0.0, 0.0], "detection_name": name, "detection_score": 0.9}
            )
        results[token].append(  # a box of another class on the car is not its match
            {
                "translation": [4.0 * t, 0.0, 0.0],
                "velocity": [9.0, 9.0],
                "detection_name": "bus",
                "detection_score": 1.0,
            }
        )
    matched = vb.match(results, pd.DataFrame(gt))
    assert len(matched) == 20 and set(matched["name"]) == {"car", "barrier"}
    tracked = vb.track_velocities(matched, 0.5, 0.3, 0.5)
    car = tracked[tracked["instance"] == "car-1"].sort_values("t")
    assert np.isnan(car["two_vx"].iloc[0]) and np.isnan(car["kf_vx"].iloc[0])  # one box: no velocity yet
    late = car.iloc[5:]
    assert abs(late["kf_vx"] - 4.0).mean() < abs(late["two_vx"] - 4.0).mean()
    assert late["kf_significant"].all()
    tracked = tracked.rename(columns={"kf_vx": "kf0.5_vx", "kf_vy": "kf0.5_vy", "kf_significant": "kf0.5_significant"})
    table = vb.errors(tracked, [0.5])
    assert len(table) == 5 * 3 and set(table["boxes"]) == {9, 9 * 2}  # every estimator on the same 18 boxes
    zero = table[(table["estimator"] == "zero velocity") & (table["GT objects"] == "moving")]
    assert float(zero["mean error (m/s)"].iloc[0]) == 4.0 and float(zero["mean error / zero velocity's"].iloc[0]) == 1


def test_tracker_settings_reads_an_evaluations_boxes_as_global_frames_in_scene_order():
    """scripts/tracker_settings.py: the results' boxes become the tracker's frames (identity ego poses, as the boxes
    are global), scene by scene in time order, with their scores, classes and head velocities."""
    ts = load_script("tracker_settings")

    class FakeNusc:
        samples = {"b1": ("B", 2.0e6), "a2": ("A", 1.5e6), "a1": ("A", 1.0e6)}

        def get(self, table, token):
            scene, stamp = self.samples[token]
            return {"scene_token": scene, "timestamp": stamp}

    box = {
        "translation": [1.0, 2.0, 0.5],
        "velocity": [0.5, 0.0],
        "detection_name": "pedestrian",
        "detection_score": 0.4,
    }
    frames = ts.frames_of({token: [box] for token in FakeNusc.samples}, FakeNusc())
    assert [f.token for f, _, _ in frames] == ["a1", "a2", "b1"]
    frame, det, boxes = frames[0]
    assert np.array_equal(frame.ego_to_global, np.eye(4)) and frame.timestamp == 1.0 and boxes == [box]
    assert det.centers.tolist() == [[1.0, 2.0, 0.5]] and det.velocities.tolist() == [[0.5, 0.0]]
    assert det.labels.tolist() == [CLASS_INDEX["pedestrian"]] and det.scores.tolist() == [0.4]
