import csv
import re
from pathlib import Path

import pytest

from smv2d.report.metrics import (
    ORACLE_WORDING,
    av2_summary_row,
    nuscenes_summary_row,
    print_metrics,
    write_main_table_report,
    write_metrics,
)
from smv2d.report.paper import TABLE_I, TABLE_III, TABLES

TEX = Path(__file__).resolve().parents[1].parent / "shared" / "paper" / "stereomv2d.tex"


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
    "mean_ap": 0.4172,
    "nd_score": 0.46,
    "mean_dist_aps": {"car": 0.61, "pedestrian": 0.5},
    "tp_errors": {"trans_err": 0.64, "scale_err": 0.268, "orient_err": 0.463, "vel_err": 0.742},  # no attr_err
    "label_tp_errors": {},
}
AV2_SUMMARY = {
    "mAP": 0.194,
    "CDS": 0.138,
    "mATE": 0.811,
    "mASE": 0.325,
    "mAOE": 0.723,
    "per_category_AP": {"REGULAR_VEHICLE": 0.5, "PEDESTRIAN": 0.25},
    "categories": ["REGULAR_VEHICLE", "PEDESTRIAN"],
    "categories_source": "given",
    "max_range_m": 150.0,
}
PROV = {
    "dataset": "synth",
    "split": "synth_val",
    "preset": "synth-cpu",
    "detector": "oracle",
    "checkpoint": "ck.pt",
    "commit": "abc1234",
    "device": "cpu",
    "date": "2025-01-01",
    "fps": None,
}


def _csv(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_summary_rows():
    row = nuscenes_summary_row(NUS_SUMMARY)
    assert row == {
        "mAP": 0.4172,
        "NDS": 0.46,
        "mATE": 0.64,
        "mASE": 0.268,
        "mAOE": 0.463,
        "mAVE": 0.742,
        "mAAE": None,
        "AP/car": 0.61,
        "AP/pedestrian": 0.5,
    }
    assert av2_summary_row(AV2_SUMMARY) == {
        "mAP": 0.194,
        "CDS": 0.138,
        "mATE": 0.811,
        "mASE": 0.325,
        "mAOE": 0.723,
        "AP/REGULAR_VEHICLE": 0.5,
        "AP/PEDESTRIAN": 0.25,
    }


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
        "dataset": "synth",
        "split": "synth_val",
        "preset": "synth-cpu",
        "detector": "oracle",
        "commit": "abc1234",
    }
    header = next(line for line in text.splitlines() if line.startswith("| mAP"))
    values = next(line for line in text.splitlines() if line.startswith("| 0.4172"))
    cells = dict(zip([c.strip() for c in header.split("|")[1:-1]], [c.strip() for c in values.split("|")[1:-1]]))
    assert cells == {
        "mAP": "0.4172",
        "NDS": "0.46",
        "mATE": "0.64",
        "mASE": "0.268",
        "mAOE": "0.463",
        "mAVE": "0.742",
        "mAAE": "",
    }


def test_write_metrics_av2_not_oracle(tmp_path):
    prov = {**PROV, "dataset": "av2", "split": "val", "detector": "faster_rcnn", "fps": 3.9}
    md, path = write_metrics(tmp_path, av2_summary_row(AV2_SUMMARY), prov, AV2_SUMMARY["per_category_AP"])
    text = md.read_text()
    assert ORACLE_WORDING not in text and "faster_rcnn" in text and "not comparable" not in text
    (rec,) = _csv(path)
    assert rec["CDS"] == "0.138" and rec["AP/PEDESTRIAN"] == "0.25" and rec["fps"] == "3.9"


def test_main_table_report_nuscenes(tmp_path):
    md, path = write_main_table_report(
        tmp_path,
        "nuscenes",
        nuscenes_summary_row(NUS_SUMMARY),
        {**PROV, "img_size": "352x128", "backbone": "ResNet-18", "frames": "2"},
    )
    assert (md.name, path.name) == ("table1_main.md", "table1_main.csv")
    recs = _csv(path)
    assert list(recs[0]) == [
        "Source",
        "Method",
        "Img Size",
        "Backbone",
        "Frames",
        "mAP",
        "NDS",
        "mATE",
        "mASE",
        "mAOE",
        "mAVE",
        "mAAE",
        "FPS",
        "Ours (paper)",
    ]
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
        "mAP",
        "CDS",
        "mATE",
        "mASE",
        "mAOE",
    ]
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


def test_checkpoint_variant_rows_and_report(tmp_path):
    """Ours (smv2d/ablation/variants.py, smv2d/report/variants.py): one flat row per test-time variant of a
    checkpoint, stereo / mono per subset, and its report."""
    import pandas as pd

    from smv2d.ablation.variants import variant_row
    from smv2d.report.variants import write_variants_report

    diag = {
        "matching_top1_accuracy": 0.9,
        "window_hit_rate_correct_history": 0.8,
        "depth_errors_m": [
            {
                "subset": "correct history",
                "RoIs": 10,
                "median mono": 2.0,
                "median prior": 2.5,
                "median stereo": 1.0,
                "median fused": 1.5,
            },
            {
                "subset": "correct history, moving",
                "RoIs": 3,
                "median mono": 2.0,
                "median prior": 3.0,
                "median stereo": 3.0,
                "median fused": 2.0,
                "median final": 2.2,
            },
        ],
    }
    row = variant_row(
        "oracle",
        ["model.motion_velocity=oracle"],
        {"row": {"mAP": 0.1, "NDS": 0.2, "mATE": 1.0, "mAVE": 2.0}, "diagnostics": diag},
    )
    assert row["stereo / mono history"] == 0.5 and row["stereo / mono moving"] == 1.5
    assert row["median final history (m)"] is None and row["median final moving (m)"] == 2.2
    assert "RoIs static" not in row and row["overrides"] == "model.motion_velocity=oracle"
    path = write_variants_report(
        pd.DataFrame([row]), {"commit": "abc", "dataset": "synth"}, tmp_path / "v.md", "T", ["intro"], "python x.py"
    )
    text = path.read_text()
    assert "| commit " in text and "abc" in text and "python x.py" in text and "| oracle " in text
    assert pd.read_csv(tmp_path / "v.csv")["stereo / mono history"].tolist() == [0.5]


def test_a_script_report_names_the_commit_and_command_it_is_given(tmp_path):
    """Ours (smv2d/report/script_report.py): the analysis scripts' md + csv; the commit comes from the caller (the
    report layer reads no git state of its own)."""
    import pandas as pd

    from smv2d.report.script_report import write_script_report

    table = pd.DataFrame({"subset": ["all"], "median (m)": [1.25]})
    text = write_script_report(
        "s",
        "Title",
        "About.",
        "Dataset: synth",
        table,
        "subset_depth.py",
        ["--runs", "a b"],
        commit="abc123",
        report_dir=tmp_path,
    )
    assert text.startswith("# Title") and "Dataset: synth. Commit abc123, " in text
    assert "Command: `python scripts/subset_depth.py --runs 'a b'`" in text and "| all " in text
    assert (tmp_path / "s.md").read_text() == text and pd.read_csv(tmp_path / "s.csv")["median (m)"].tolist() == [1.25]
