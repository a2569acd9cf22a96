import csv
import re
import math
from pathlib import Path

import pytest

from smv2d.report.metrics import (ORACLE_WORDING, av2_summary_row, nuscenes_summary_row, print_metrics,
                                  write_main_table_report, write_metrics)
from smv2d.report.paper import TABLE_I, TABLE_III, TABLES

TEX = Path(__file__).resolve().parents[1].parent / "shared" / "paper" / "stereomv2d.tex"


def load_script(name: str):
    """scripts/<name>.py as a module (the scripts are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _clean(cell: str) -> str:
    cell = re.sub(r"\\rowcolor\{[^}]*\}|\\cite\{[^}]*\}|\$\\(up|down)arrow\$", "", cell)
    cell = re.sub(r"\\textbf\{([^}]*)\}", r"\1", cell)
    cell = re.sub(r"\$(\d+)\\times(\d+)\$", r"\1x\2", cell)
    cell = cell.replace("$\\sim", "~").replace("\\ddag", "‡").replace("\\dag", "†").replace("$", "")
    return " ".join(cell.split())


def _tex_tables() -> dict[str, dict]:
    tables = {}
    for body in re.findall(r"\\begin\{table\*?\}(.*?)\\end\{table\*?\}", TEX.read_text(encoding="utf-8"), re.S):
        label = re.search(r"\\label\{([^}]*)\}", body).group(1)
        caption = _clean(re.search(r"\\caption\{(.*?)\}\s*\\label", body, re.S).group(1))
        rows = []
        for line in re.search(r"\\toprule(.*?)\\bottomrule", body, re.S).group(1).split("\\\\"):
            line = line.replace("\\midrule", "").strip()
            if line:
                rows.append(("\\rowcolor" in line, [_clean(c) for c in line.split("&")]))
        tables[label] = {"caption": caption, "header": rows[0][1], "rows": rows[1:]}
    return tables


def _same(value, tex_cell: str) -> bool:
    if value is None:
        return tex_cell == "-"
    if isinstance(value, float):
        return re.fullmatch(r"-?\d+(\.\d+)?", tex_cell) is not None and float(tex_cell) == value
    return value == tex_cell


@pytest.mark.skipif(not TEX.is_file(), reason=f"the paper's tex is not at {TEX} (shared/ beside the clone)")
@pytest.mark.parametrize("number", sorted(TABLES))
def test_paper_tables_match_the_tex(number):
    table = TABLES[number]
    tex = _tex_tables()[table.label]
    assert table.caption == tex["caption"]
    assert list(table.columns) == tex["header"]
    assert len(table.rows) == len(tex["rows"]), f"{table.title}: row count differs from the tex"
    for row, (gray, cells) in zip(table.rows, tex["rows"]):
        assert len(row.cells) == len(cells), (table.title, row.label, cells)
        for col, value, cell in zip(table.columns, row.cells, cells):
            assert _same(value, cell), f"{table.title} {row.label} {col}: transcribed {value!r}, tex {cell!r}"
        if number <= 3:  # the paper's own method is the gray row
            assert row.ours == gray, (table.title, row.label)
    if number > 3:  # ablations: the full model (39.5 mAP / 42.9 NDS) is the one row marked ours
        ours = [dict(zip(table.columns, r.cells)) for r in table.rows if r.ours]
        assert [(r["mAP"], r["NDS"]) for r in ours] == [(39.5, 42.9)]


NUS_SUMMARY = {
    "mean_ap": 0.4172, "nd_score": 0.46, "mean_dist_aps": {"car": 0.61, "pedestrian": 0.5},
    "tp_errors": {"trans_err": 0.64, "scale_err": 0.268, "orient_err": 0.463, "vel_err": 0.742},  # no attr_err
    "label_tp_errors": {},
}
AV2_SUMMARY = {"mAP": 0.194, "CDS": 0.138, "mATE": 0.811, "mASE": 0.325, "mAOE": 0.723,
               "per_category_AP": {"REGULAR_VEHICLE": 0.5, "PEDESTRIAN": 0.25},
               "categories": ["REGULAR_VEHICLE", "PEDESTRIAN"], "categories_source": "given", "max_range_m": 150.0}
PROV = {"dataset": "synth", "split": "synth_val", "preset": "synth-cpu", "detector": "oracle", "checkpoint": "ck.pt",
        "commit": "abc1234", "device": "cpu", "date": "2025-01-01", "fps": None}


def _csv(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_summary_rows():
    row = nuscenes_summary_row(NUS_SUMMARY)
    assert row == {"mAP": 0.4172, "NDS": 0.46, "mATE": 0.64, "mASE": 0.268, "mAOE": 0.463, "mAVE": 0.742,
                   "mAAE": None, "AP/car": 0.61, "AP/pedestrian": 0.5}
    assert av2_summary_row(AV2_SUMMARY) == {"mAP": 0.194, "CDS": 0.138, "mATE": 0.811, "mASE": 0.325, "mAOE": 0.723,
                                            "AP/REGULAR_VEHICLE": 0.5, "AP/PEDESTRIAN": 0.25}


def test_write_metrics_nuscenes(tmp_path):
    row = nuscenes_summary_row(NUS_SUMMARY)
    md, path = write_metrics(tmp_path, row, PROV, {"car": 0.61, "pedestrian": 0.5})
    assert (md.name, path.name) == ("metrics.md", "metrics.csv")
    text = md.read_text()
    assert ORACLE_WORDING in text and "abc1234" in text and "synth-cpu" in text and "not comparable" in text
    assert "0.4172" in text and "| car " in text
    (rec,) = _csv(path)
    assert rec["mAP"] == "0.4172" and rec["NDS"] == "0.46" and rec["AP/car"] == "0.61"
    assert rec["mAAE"] == "" and rec["fps"] == ""  # missing: empty, not 0
    assert {k: rec[k] for k in ("dataset", "split", "preset", "detector", "commit")} == {
        "dataset": "synth", "split": "synth_val", "preset": "synth-cpu", "detector": "oracle", "commit": "abc1234"}
    header = next(line for line in text.splitlines() if line.startswith("| mAP"))
    values = next(line for line in text.splitlines() if line.startswith("| 0.4172"))
    cells = dict(zip([c.strip() for c in header.split("|")[1:-1]], [c.strip() for c in values.split("|")[1:-1]]))
    assert cells == {"mAP": "0.4172", "NDS": "0.46", "mATE": "0.64", "mASE": "0.268", "mAOE": "0.463",
                     "mAVE": "0.742", "mAAE": ""}


def test_write_metrics_av2_not_oracle(tmp_path):
    prov = {**PROV, "dataset": "av2", "split": "val", "detector": "faster_rcnn", "fps": 3.9}
    md, path = write_metrics(tmp_path, av2_summary_row(AV2_SUMMARY), prov, AV2_SUMMARY["per_category_AP"])
    text = md.read_text()
    assert ORACLE_WORDING not in text and "faster_rcnn" in text and "not comparable" not in text
    (rec,) = _csv(path)
    assert rec["CDS"] == "0.138" and rec["AP/PEDESTRIAN"] == "0.25" and rec["fps"] == "3.9"


def test_main_table_report_nuscenes(tmp_path):
    md, path = write_main_table_report(tmp_path, "nuscenes", nuscenes_summary_row(NUS_SUMMARY),
                                       {**PROV, "img_size": "352x128", "backbone": "ResNet-18", "frames": "2"})
    assert (md.name, path.name) == ("table1_main.md", "table1_main.csv")
    recs = _csv(path)
    assert list(recs[0]) == ["Source", "Method", "Img Size", "Backbone", "Frames", "mAP", "NDS", "mATE", "mASE",
                             "mAOE", "mAVE", "mAAE", "FPS", "Ours (paper)"]
    assert len(recs) == len(TABLE_I.rows) + 1
    assert all(r["Source"] == "paper (Table I)" for r in recs[:-1])
    assert recs[5]["Method"] == "StereoMV2D-S*" and recs[5]["FPS"] == "3.9/19.4" and recs[5]["Ours (paper)"] == "yes"
    graph = next(r for r in recs if r["Method"] == "GraphDETR4D†")
    assert graph["mATE"] == "" and graph["NDS"] == "0.577"
    assert next(r for r in recs if r["Method"] == "PETRv2")["mATE"] == "0.690"  # as printed in the paper
    ours = recs[-1]
    assert ours["Source"] == f"measured: synth, synth-cpu, {ORACLE_WORDING}, commit abc1234"
    assert (ours["mAP"], ours["mAAE"], ours["FPS"], ours["Img Size"]) == ("0.4172", "", "", "352x128")
    text = md.read_text()
    assert "not comparable" in text and "paper's published numbers on nuScenes val" in text and ORACLE_WORDING in text


def test_main_table_report_av2(tmp_path):
    prov = {**PROV, "dataset": "av2", "split": "val", "detector": "faster_rcnn"}
    md, path = write_main_table_report(tmp_path, "av2", av2_summary_row(AV2_SUMMARY), prov)
    assert md.name == "table3_av2.md"
    recs = _csv(path)
    assert [c for c in recs[0] if c in ("mAP", "CDS", "mATE", "mASE", "mAOE", "NDS")] == [
        "mAP", "CDS", "mATE", "mASE", "mAOE"]
    assert len(recs) == len(TABLE_III.rows) + 1 and recs[0]["Source"] == "paper (Table III)"
    assert recs[-1]["CDS"] == "0.138" and recs[-1]["Source"].startswith("measured: av2, synth-cpu, faster_rcnn")
    assert "not comparable" not in md.read_text() and "AV2 val" in md.read_text()
    with pytest.raises(ValueError):
        write_main_table_report(tmp_path, "kitti", {}, prov)


def test_print_metrics():
    from rich.console import Console

    console = Console(record=True, width=100)
    print_metrics(nuscenes_summary_row(NUS_SUMMARY), None, console)
    out = console.export_text()
    assert "0.4172" in out and "pedestrian" in out


def test_test_time_variant_rows_and_report(tmp_path):
    """Ours (smv2d/report/test_time.py): one flat row per test-time variant, stereo / mono per subset."""
    import pandas as pd

    from smv2d.report.test_time import variant_row, write_variants_report

    diag = {"matching_top1_accuracy": 0.9, "window_hit_rate_correct_history": 0.8, "depth_errors_m": [
        {"subset": "correct history", "RoIs": 10, "median mono": 2.0, "median prior": 2.5, "median stereo": 1.0,
         "median fused": 1.5},
        {"subset": "correct history, moving", "RoIs": 3, "median mono": 2.0, "median prior": 3.0,
         "median stereo": 3.0, "median fused": 2.0, "median final": 2.2}]}
    row = variant_row("oracle", ["model.motion_velocity=oracle"],
                      {"row": {"mAP": 0.1, "NDS": 0.2, "mATE": 1.0, "mAVE": 2.0}, "diagnostics": diag})
    assert row["stereo / mono history"] == 0.5 and row["stereo / mono moving"] == 1.5
    assert row["median final history (m)"] is None and row["median final moving (m)"] == 2.2
    assert "RoIs static" not in row and row["overrides"] == "model.motion_velocity=oracle"
    path = write_variants_report(pd.DataFrame([row]), {"commit": "abc", "dataset": "synth"}, tmp_path / "v.md",
                                 "T", ["intro"], "python x.py")
    text = path.read_text()
    assert "| commit " in text and "abc" in text and "python x.py" in text and "| oracle " in text
    assert pd.read_csv(tmp_path / "v.csv")["stereo / mono history"].tolist() == [0.5]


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
    pd.DataFrame({"group": ["mixed", "mono", "mono"], "run": ["a", "b", "c"], "seed": [0, 0, 1],
                  "mAP": [0.2, 0.18, 0.17], "NDS": [0.23, 0.21, 0.2], "AP/car": [0.1, 0.2, 0.3]}).to_csv(earlier, index=False)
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
    base = {"sample": [0, 0, 1, 1], "camera": [0, 1, 0, 1], "identity": [1, 2, 1, 3], "gt_depth": [10.0, 20.0, 10.0, 30.0],
            "moving": [False, True, False, False]}
    mono = pd.DataFrame({**base, "depth_mono": [12.0, 21.0, 11.0, 33.0], "depth_final": [11.0, 20.5, 11.0, 32.0]})
    mixed = pd.DataFrame({**base, "depth_mono": [13.0, 22.0, 11.0, 34.0], "depth_final": [10.2, 22.0, 10.4, 33.0],
                          "history": [True, True, True, None], "in_previous": [True, True, True, False]})
    table = module.table([mono], {"mixed": [mixed]}).set_index("subset")
    static = table.loc["stereo reference, static"]
    assert static["RoIs (mean over runs)"] == 2
    assert static["median final (group)"] == pytest.approx(0.3) and static["median final, mono queries"] == pytest.approx(1.0)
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
    df = pd.DataFrame({"sample": np.arange(n) // 2, "camera": camera, "gt_depth": gt, "depth_mono": mono,
                       "depth_stereo": stereo, "depth_fused": 0.5 * (mono + stereo), "window_lo": 0.5 * gt,
                       "window_hi": 2.0 * gt, "dummy_mass": 0.1, "moving_prob": 0.2, "parallax": 3.0,
                       "history": True})
    table = module.table({"run": df}).set_index(["run", "fusion"])
    with_camera = table.loc[("run", "selector: + camera"), "median all"]
    without = table.loc[("run", "selector: gate"), "median all"]
    assert with_camera < 0.5 * without
    assert table.loc[("mean over runs", "selector: + camera"), "median all"] == with_camera
    with pytest.raises(SystemExit, match="no column parallax"):
        (tmp_path / "eval_synth_val").mkdir()
        df.drop(columns="parallax").to_csv(tmp_path / "eval_synth_val" / "diagnostics.csv", index=False)
        module.load(tmp_path, "synth_val")
