"""`smv2d ladder`: the rungs are the configs they say they are, and the report is built from finished runs."""

import json

import pandas as pd
import pytest

from smv2d.ablation.ladder import OFF, OURS, RUNGS, ladder, plan_ladder
from smv2d.ablation.runner import AblationError, config_key
from smv2d.config import get_preset
from smv2d.config.presets import OUR_STEREO
from smv2d.errors import ConfigError


def test_the_rungs_are_the_presets_and_each_states_every_switch(tmp_path):
    rows = plan_ladder("synth-cpu", [], [0, 1, 2], tmp_path)
    by = {}
    for r in rows:
        by.setdefault(r.row.label, []).append(r)
    assert list(by) == [label for label, _, _, _ in RUNGS]
    assert [r.seed for r in by["ours"]] == [0, 1, 2] and [r.seed for r in by["mono queries"]] == [0, 1, 2]
    assert [r.seed for r in by["paper-faithful"]] == [0]
    # the CPU preset is "ours", synth-cpu-paper is the paper-faithful rung: the same runs, the same cache keys
    assert by["ours"][0].key == config_key(get_preset("synth-cpu"))
    assert by["paper-faithful"][0].key == config_key(get_preset("synth-cpu-paper"))
    for label, _, sets, _ in RUNGS:  # every rung names every switch, so a preset change cannot move a rung
        assert set(OUR_STEREO) <= {s.split("=")[0] for s in sets}, label
    m = by["both oracles"][0].cfg.model
    assert m.oracle_matching and m.oracle_prior_noise == 0.1
    paper = by["paper-faithful"][0].cfg.model
    assert not paper.detach_matching and not paper.prior_validity
    assert all(str(getattr(paper, k.split(".")[1])).lower() == v for k, v in OFF.items())
    assert all(str(getattr(by["ours"][0].cfg.model, k.split(".")[1])).lower() == v for k, v in OURS.items())
    assert len({r.key for r in rows}) == len(rows), "two rungs would share a run"
    with pytest.raises(ConfigError, match="unknown rung.*valid rungs: both oracles"):
        plan_ladder("synth-cpu", [], [0], tmp_path, only=["ours - everything"])


def _finish(row, mAP, top1):
    """A finished run as the runner leaves it: the eval's metrics.csv and metrics_summary.json."""
    (row.work_dir / "eval").mkdir(parents=True)
    pd.DataFrame(
        [{"mAP": mAP, "NDS": mAP + 0.05, "dataset": "synth (/w)", "detector": "oracle", "device": "cpu"}]
    ).to_csv(row.work_dir / "eval" / "metrics.csv", index=False)
    diag = {
        "matching_top1_accuracy": top1,
        "gate": {"mean_c_stereo_closer": 0.6},
        "depth_errors_m": [
            {"subset": "correct history", "median mono": 2.0, "median prior": 1.5, "median stereo": 1.0},
            {"subset": "all RoIs", "median fused": 1.2},
        ],
    }
    (row.work_dir / "eval" / "metrics_summary.json").write_text(json.dumps({"diagnostics": diag}))


def test_collect_reports_the_finished_rungs_with_their_seed_spread(tmp_path):
    work, reports = tmp_path / "w", tmp_path / "r"
    rows = plan_ladder("synth-cpu", [], [0, 1], work, only=["ours", "mono queries"])
    for r, mAP in zip(rows, (0.14, 0.12, 0.10, 0.11)):
        _finish(r, mAP, 0.9 if r.row.label == "ours" else None)
    ladder(seeds=[0, 1], work_dir=work, report_dir=reports, collect=True, only=["ours", "mono queries"])
    text = (reports / "stereo_ladder.md").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("| ours "))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[2:5] == ["0,1", "13.0", "1.0"], cells  # mean mAP 13 %, half the spread 1 point
    assert "0.9" in cells and "synth" in text and "not comparable" in text
    csv = pd.read_csv(reports / "stereo_ladder.csv")
    finished = csv[csv["status"] == "finished"]  # --only trains some rungs, the report lists all of them
    assert len(finished) == 4 and set(finished["rung"]) == {"ours", "mono queries"} and len(csv) > 4
    assert (reports / "figures" / "stereo_ladder.png").stat().st_size > 10_000
    # a fresh work dir (a new machine): the runs in the report's CSV keep their values, by configuration key
    ladder(seeds=[0, 1], work_dir=tmp_path / "fresh", report_dir=reports, collect=True, only=["ours", "mono queries"])
    kept = pd.read_csv(reports / "stereo_ladder.csv").query("status == 'finished'")
    assert len(kept) == 4 and set(kept["source"]) == {"report csv"}
    assert kept.set_index("key")["mAP"].to_dict() == finished.set_index("key")["mAP"].to_dict()
    assert "were not in the work dir" in (reports / "stereo_ladder.md").read_text()
    (reports / "stereo_ladder.csv").unlink()  # without that CSV, an unfinished rung is named, the report still written
    (rows[-1].work_dir / "eval" / "metrics.csv").unlink()
    with pytest.raises(AblationError, match="not finished: mono queries seed 1"):
        ladder(seeds=[0, 1], work_dir=work, report_dir=reports, collect=True, only=["ours", "mono queries"])
    assert "missing" in pd.read_csv(reports / "stereo_ladder.csv")["status"].tolist()


def test_the_ladder_on_the_demos_stage_two_plans_the_rungs_it_can_build(tmp_path):
    """On synth-cpu-stereo (an isolated branch, which needs the gate loss) the rungs that switch the gate loss off
    cannot be built: `--only` runs the others, and the report's list leaves those out instead of failing."""
    only = ["ours", "temporal prior only", "mono queries"]
    rows = plan_ladder("synth-cpu-stereo", [], [0], tmp_path, only=only)
    assert [r.row.label for r in rows] == only
    assert not rows[2].cfg.model.stereo_isolated and rows[1].cfg.model.stereo_sweep is False
    listed = plan_ladder("synth-cpu-stereo", [], [0], tmp_path, skip_invalid=True)
    assert "ours - gate loss" not in {r.row.label for r in listed} and len({r.row.label for r in listed}) < len(RUNGS)
    with pytest.raises(ConfigError, match="gate_loss_weight"):
        plan_ladder("synth-cpu-stereo", [], [0], tmp_path)
