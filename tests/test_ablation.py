"""`smv2d ablate`: the specs of Tables IV-VIII against the paper, profiles, dry runs, command lines a
cluster can run, bad specs, and the smoke profile end to end (all five tables, cached on a rerun)."""

import dataclasses
import json
import shlex
import shutil
import signal
from pathlib import Path

import pandas as pd
import pytest

from smv2d.ablation.ablate import ablate
from smv2d.ablation.profiles import PROFILES, scale_image_size
from smv2d.ablation.runner import all_runs, config_key, eval_device, plan
from smv2d.ablation.spec import available, load_spec
from smv2d.cli.app import main
from smv2d.config import apply_overrides, get_preset
from smv2d.errors import ConfigError
from smv2d.report.paper import TABLES

SPECS = {"query": 4, "fusion": 5, "matching": 6, "region": 7, "detector": 8}


def run_cli(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out, err = capsys.readouterr()
    return e.value.code or 0, out, err


PROBES = ("probe_ego_speed", "probe_moving", "probe_new_objects", "probe_occluders")


def test_one_spec_per_table():
    assert set(available()) == set(SPECS) | set(PROBES)
    from smv2d.ablation.spec import load_specs

    assert [s.name for s in load_specs("all")] == list(SPECS)  # the paper's tables, in table order
    assert [s.name for s in load_specs("probes")] == sorted(PROBES)


@pytest.mark.parametrize("name", SPECS)
def test_spec_rows_carry_the_papers_values(name):
    spec = load_spec(name)
    assert spec.table == SPECS[name]
    paper = TABLES[spec.table].records()
    ours = [row for row in spec.rows if not row.paper]  # rows beyond the paper's: labelled so, no paper cells
    assert all(row.label.endswith("(ours)") and not row.is_base for row in ours)
    assert len(spec.rows) - len(ours) == len(paper)
    for row, rec in zip([row for row in spec.rows if row.paper], paper):
        assert row.paper == {k: v for k, v in rec.items() if k != "ours"}, row.label
        assert row.is_base == rec["ours"], row.label
    assert set(spec.metrics) <= set(TABLES[spec.table].columns)


def test_paper_dry_run_lists_table_iv_with_24_epochs(capsys):
    code, out, _ = run_cli(["ablate", "query", "--profile", "paper", "--dry-run"], capsys)
    assert code == 0
    rows = [line for line in out.splitlines() if line.startswith("- ")]
    assert [r.split("  [")[0][2:] for r in rows] == ["fixed 300", "fixed 900", "fixed 1500", "mono", "stereo", "mixed"]
    assert all("24 epochs" in r for r in rows)
    assert "model.query=fixed model.num_fixed_queries=300" in out and "stereomv2d-s-r50 + train.epochs=24" in out


def test_profiles_scale_rows_and_keep_them_distinct():
    assert scale_image_size("704x256", 0.25) == "192x64" and scale_image_size("1600x640", 0.25) == "416x160"
    assert scale_image_size("1600x640", 1.0) == "1600x640"
    plans = plan([load_spec("detector")], PROFILES["synthetic"], [], Path("w"))["detector"]
    assert [r.cfg.data.image_size for r in plans] == [(192, 64)] * 3 + [(416, 160)] * 6
    assert {r.cfg.train.max_iters for r in plans} == {720}
    assert [r.seed for r in plans] == [0, 1, 2] * 3  # every row a claim compares runs three seeds
    assert [r.is_noise for r in plans] == [False, True, True] * 3
    assert len({r.key for r in plans}) == 9
    paper = plan([load_spec("detector")], PROFILES["paper"], [], Path("w"))["detector"]
    assert [r.cfg.data.image_size for r in paper] == [(704, 256), (1600, 640), (1600, 640)]


def test_rows_load_the_profiles_warm_start_frozen_unless_their_spec_opts_out(tmp_path, capsys):
    plans = plan([load_spec(n) for n in SPECS], PROFILES["synthetic"], [], Path("w"))
    warms = {r.needs.key if r.needs else None: r.needs for rows in plans.values() for r in rows}
    assert None not in warms  # every row of the five tables loads a warm start ...
    by_detector = {w.cfg.model.detector: w for w in warms.values()}
    assert sorted(by_detector) == ["faster_rcnn", "yolox"] and len(warms) == 2  # ... one per 2D detector
    for warm in warms.values():  # the demo's image stage: the detector alone first, then with mono queries
        assert warm.preset == "synth-cpu-image" and warm.cfg.model.query == "mono"
        assert warm.cfg.train.max_iters == 1260 and warm.cfg.train.detector_pretrain_iters == 540
        assert not warm.cfg.model.freeze_image_stage and warm.cfg.train.seed == 0
        assert warm.cfg.model.fpn_strides == (8, 16, 32)  # the trained detectors' levels
    for rows in plans.values():
        for r in rows:
            m, warm = r.cfg.model, r.needs
            assert warm.cfg.model.detector == m.detector and m.freeze_detector2d  # its own detector, frozen
            assert m.pretrained == str(Path("w") / warm.key / "latest.pth") and m.freeze_image_stage
            assert m.feature_cache_mb > 0 and not any("pretrained" in o for o in r.row_diff)
            assert m.feature_cache_dir == str(Path("w") / warm.key / "features")  # shared by the rows, on disk
    base = next(r for r in plans["fusion"] if r.row.is_base and not r.is_noise)
    assert (
        base.preset == "synth-cpu-stereo" and base.cfg.model.query == "mixed"
    )  # the tables' base: the demo's 3D stage
    warm = by_detector["faster_rcnn"]
    assert list(all_runs(plans))[0] == warm.key
    code, out, _ = run_cli(["ablate", "fusion", "--profile", "synthetic", "--dry-run"], capsys)
    assert code == 0
    assert (
        f"- warm start (ours: the rows' frozen image stage, detector faster_rcnn)  [{warm.key}]  iterations: 1260"
        in out
    )
    assert f"model.pretrained={Path('work_dirs/ablate/synthetic') / warm.key / 'latest.pth'}" in out
    own = _spec(tmp_path, 'warm_start = false\n[[rows]]\nlabel = "a"\nset = ["model.fusion=avg"]\n')
    for rows, _profile in (
        (plan([load_spec(own)], PROFILES["synthetic"], [], Path("w"))["mine"], "synthetic"),
        (plan([load_spec("fusion")], PROFILES["paper"], [], Path("w"))["fusion"], "paper"),
    ):
        assert all(r.needs is None and not r.cfg.model.freeze_image_stage and not r.cfg.model.pretrained for r in rows)


def test_the_default_row_is_shared_between_tables():
    """Tables IV and V share their default row (the tables' base); VI's and VII's default rows differ from it only by
    the cues their labels exclude (our distance / position matching terms, our photometric cost)."""
    from smv2d.ablation.runner import config_diff

    plans = plan([load_spec(n) for n in ("query", "fusion", "matching", "region")], PROFILES["smoke"], [], Path("w"))
    base = {name: next(r for r in rows if r.row.is_base) for name, rows in plans.items()}
    assert base["query"].key == base["fusion"].key
    assert sorted(config_diff(base["query"].cfg, base["matching"].cfg)) == [
        "model.matching_distance=false",
        "model.matching_position=false",
        f"name={base['matching'].cfg.name}",
    ]
    assert sorted(config_diff(base["query"].cfg, base["region"].cfg)) == [
        "model.stereo_pixels=false",
        "model.stereo_zncc_logits=false",
        "model.stereo_zncc_only=false",
        f"name={base['region'].cfg.name}",
    ]


@pytest.mark.parametrize("profile", list(PROFILES))
def test_printed_commands_rebuild_each_rows_config(profile, capsys):
    code, out, _ = run_cli(["ablate", "all", "--profile", profile, "--print-commands"], capsys)
    assert code == 0
    plans = plan([load_spec(n) for n in SPECS], PROFILES[profile], [], Path("work_dirs/ablate") / profile)
    by_key = all_runs(plans)  # the warm start (if the profile has one) included, first
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == len(by_key)
    if PROFILES[profile].warm_start is not None:
        assert lines[0].split("--work-dir ")[1].split()[0].endswith(next(iter(by_key)))
    for line in lines:
        train, evaluate = line.split(" && ")
        argv = shlex.split(train)
        assert argv[:2] == ["smv2d", "train"] and shlex.split(evaluate)[:2] == ["smv2d", "eval"]
        sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
        cfg = apply_overrides(get_preset(argv[2]), sets)
        key = config_key(cfg)
        assert key in by_key and cfg == by_key[key].cfg
        assert argv[argv.index("--work-dir") + 1].endswith(key)


@pytest.mark.parametrize("device,expected", [("cuda", "cuda"), ("auto", "cpu"), ("cpu", "cpu")])
def test_printed_commands_evaluate_where_the_runner_would(device, expected, capsys):
    code, out, _ = run_cli(["ablate", "query", "--profile", "smoke", "--print-commands", "--device", device], capsys)
    assert code == 0
    for line in (line for line in out.splitlines() if line.strip()):
        train, evaluate = (shlex.split(part) for part in line.split(" && "))
        assert train[train.index("--device") + 1] == device
        assert evaluate[evaluate.index("--device") + 1] == expected == eval_device(device)


def test_row_keys_ignore_the_name_the_bookkeeping_and_defaults():
    cfg = get_preset("synth-cpu")
    same = apply_overrides(
        cfg, ["name=other", "train.log_interval=3", "data.num_workers=0", f"model.fusion={cfg.model.fusion}"]
    )
    assert config_key(same) == config_key(cfg)
    assert config_key(apply_overrides(cfg, ["model.fusion=avg"])) != config_key(cfg)
    assert config_key(apply_overrides(cfg, ["train.seed=1"])) != config_key(cfg)


def _spec(tmp_path, body, name="mine"):
    path = tmp_path / f"{name}.toml"
    path.write_text('table = 5\ntitle = "t"\nbase = "stereomv2d-s-r50"\nmetrics = ["mAP", "NDS"]\n' + body)
    return path


@pytest.mark.parametrize(
    "body, message",
    [
        ('[[rows]]\nlabel = "a"\nset = ["model.nope=1"]\n', r"mine\.toml: row 1 \('a'\): .*model\.nope"),
        ('[[rows]]\nlabel = "a"\nset = ["model.fusion=best"]\n', r"row 1 \('a'\): .*model\.fusion.*avg"),
        ('[[rows]]\nlabel = "a"\nset = ["model.fusion=statistic"]\n', r"row 1 \('a'\): .*changes nothing"),
        (
            '[[rows]]\nlabel = "a"\nset = ["model.fusion=avg"]\n[[rows]]\nlabel = "b"\nset = ["model.fusion=avg"]\n',
            r"row 2 \('b'\): resolves to the same config as row 'a'",
        ),
        (
            '[[rows]]\nlabel = "a"\nset = ["model.fusion=avg"]\npaper = { Speed = 1 }\n',
            r"row 1 .*Speed.*not columns of Table V",
        ),
        ('[[rows]]\nlabel = "a"\nsett = ["model.fusion=avg"]\n', r"row 1 .*unknown key.*sett"),
        ("colour = 1\n", r"top level: unknown key.*colour"),
        (
            '[[rows]]\nlabel = "a"\nset = "model.fusion=avg"\n',
            r"row 1 \('a'\): set = 'model.fusion=avg': expected a list",
        ),
        (
            'claims = ["mAP: a > b"]\n[[rows]]\nlabel = "a"\nset = ["model.fusion=avg"]\n',
            r"claims: .*no row labelled 'b'",
        ),
        (
            'claims = ["FPS: a > a"]\n[[rows]]\nlabel = "a"\nset = ["model.fusion=avg"]\n',
            r"claims: .*METRIC one of .*'mAP', 'NDS'",
        ),
        ('claims = ["mAP: a = a"]\n[[rows]]\nlabel = "a"\nset = ["model.fusion=avg"]\n', r"claims: .*valid operators"),
        (
            'warm_start = "no"\n[[rows]]\nlabel = "a"\nset = ["model.fusion=avg"]\n',
            r"mine\.toml: warm_start: 'no': expected true",
        ),
        (
            '[[rows]]\nlabel = "a"\nset = ["model.fusion=avg"]\nnoise = true\n[[rows]]\nlabel = "b"\nset = ["model.fusion=attn"]\n'
            "noise = true\n",
            r"rows: noise = true on \['a', 'b'\]: at most one row",
        ),
        (
            '[[rows]]\nlabel = "a"\nset = ["model.fusion=avg"]\nnoise = "yes"\n',
            r"row 1 \('a'\): base / noise must be true or false",
        ),
    ],
)
def test_bad_specs_name_the_file_and_row(tmp_path, body, message):
    with pytest.raises(ConfigError, match=message):
        load_spec(_spec(tmp_path, body))


def test_unknown_ablation_and_profile(capsys):
    code, _, err = run_cli(["ablate", "speed", "--dry-run"], capsys)
    assert code == 1 and "unknown ablation 'speed'" in err and "fusion" in err
    code, _, err = run_cli(["ablate", "fusion", "--profile", "huge", "--dry-run"], capsys)
    assert code == 1 and "unknown profile 'huge'" in err and "smoke" in err


def test_smoke_profile_all_tables_then_cached(tmp_path, capsys):
    """What CI regenerates: every table of the smoke profile, each row with numeric metrics."""
    work, reports = tmp_path / "work", tmp_path / "reports"
    ablate("all", "smoke", work_dir=work, report_dir=reports, jobs=2, progress=False, allow_dirty=True)
    out = capsys.readouterr().out
    for name, number in SPECS.items():
        spec = load_spec(name)
        assert f"Table {TABLES[number].roman}: {spec.title}" in out
        md = (reports / f"{name}.md").read_text()
        assert "(paper)" in md and "(ours)" in md and "## Provenance" in md and "smoke" in md
        csv = pd.read_csv(reports / f"{name}.csv")
        assert list(csv["row"]) == [r.label for r in spec.rows]
        for metric in spec.metrics:
            assert pd.to_numeric(csv[f"ours_{metric}"]).notna().all(), (name, metric)
        assert (reports / "figures" / f"ablation_{name}.png").stat().st_size > 10_000
        assert f"({name}.md)" in (reports / "README.md").read_text()
    # Ours: the Memory column is the allocator's peak of one training step (bench's), the process's peak beside it
    region = pd.read_csv(reports / "region.csv")
    assert (region["ours_Memory"] > 0).all() and (region["Memory_process"] > region["ours_Memory"]).all()
    steps = [json.loads(p.read_text()) for p in work.glob("*/train_step_memory.json")]
    assert len(steps) == len(load_spec("region").rows) and sorted(region["ours_Memory"]) == sorted(
        s["train_step_mb"] for s in steps
    )
    detector = pd.read_csv(reports / "detector.csv")
    assert (detector["ours_FPS"] > 0).all()
    # Ours: the FPS column is each row timed again alone once every row had run; the eval's FPS is kept beside it
    assert (detector["FPS_concurrent"] > 0).all() and (detector["ours_FPS"] != detector["FPS_concurrent"]).all()
    assert "FPS_concurrent" not in pd.read_csv(reports / "query.csv").columns  # tables without FPS: not timed
    timed = [json.loads(p.read_text()) for p in work.glob("*/fps_alone.json")]
    assert len(timed) == len(load_spec("detector").rows) and all(t["frames"] == 2 for t in timed)

    events = []
    row_dir = next(p for p in work.iterdir() if p.is_dir())
    shutil.rmtree(row_dir / "eval")  # an interrupted row: trained, not evaluated
    from smv2d.ablation import runner

    plans = plan([load_spec(n) for n in SPECS], PROFILES["smoke"], [], work)
    runner.run(plans, 1, "cpu", lambda event, row, detail: events.append((event, row.key)))
    assert [k for e, k in events if e == "start"] == [row_dir.name]
    assert sum(e == "cached" for e, _ in events) == len(all_runs(plans)) - 1
    log = (row_dir / "ablate.log").read_text()
    assert log.count("$ smv2d train") == 2 and "trained 4 iterations" in log  # resumed: nothing retrained


def test_rows_start_longest_first_by_the_reports_measured_times(tmp_path):
    from smv2d.ablation.runner import longest_first, recorded_wall_times

    rows = plan([load_spec("region")], PROFILES["synthetic"], [], tmp_path)["region"]
    centre, entire = (
        next(r for r in rows if r.row.label == label and not r.is_noise) for label in ("RoI center", "entire RoI")
    )
    pd.DataFrame({"key": [centre.key, entire.key], "wall_s": [428.0, 384.0]}).to_csv(
        tmp_path / "region.csv", index=False
    )
    (tmp_path / "notes.csv").write_text("a,b\n1,2\n")  # a csv of something else is ignored
    expected = recorded_wall_times(tmp_path)
    assert expected == {centre.key: 428.0, entire.key: 384.0}
    order = longest_first(rows, expected)
    assert [r.key for r in order][-2:] == [centre.key, entire.key]  # unknown (the noise seeds) first, then 428 s, 384 s
    assert longest_first(rows, {}) == rows  # nothing measured: the plan's order

    # A changed profile gives every row a new key: the same spec / row / seed's time orders it instead.
    pd.DataFrame(
        {
            "key": ["old1", "old2"],
            "wall_s": [100.0, 900.0],
            "ablation": ["region", "region"],
            "row": ["RoI center", "entire RoI"],
            "seed": [0, 0],
        }
    ).to_csv(tmp_path / "region.csv", index=False)
    by_label = recorded_wall_times(tmp_path)
    assert by_label["region/entire RoI/seed0"] == 900.0 and by_label["old1"] == 100.0
    order = longest_first(rows, by_label)
    assert [r.key for r in order][-2:] == [entire.key, centre.key]


def test_the_reports_index_is_ordered_by_the_papers_table_numbers(tmp_path):
    from smv2d.report.ablation import INDEX_BEGIN, INDEX_END, update_index

    lines = [
        f"- [Table {n}: t]({name}.md) ([csv]({name}.csv)), profile smoke"
        for n, name in (("VII", "region"), ("V", "fusion"), ("IV", "query"), ("VIII", "detector"), ("VI", "matching"))
    ]
    (tmp_path / "README.md").write_text(
        f"# Reports\n\ntext kept\n\n{INDEX_BEGIN}\n" + "\n".join(lines) + f"\n{INDEX_END}\ntail kept\n"
    )
    text = update_index(tmp_path, []).read_text()
    names = [l.split("](", 1)[1].split(".md")[0] for l in text.splitlines() if l.startswith("- [Table")]
    assert names == ["query", "fusion", "matching", "region", "detector"]
    assert text.startswith("# Reports\n\ntext kept\n") and text.endswith("tail kept\n")


def test_a_row_another_process_holds_is_waited_for_and_not_trained_again(tmp_path, monkeypatch):
    """Two `smv2d ablate` on one work dir: the second waits on the row's lock, then finds it finished."""
    import subprocess
    import sys

    from smv2d.ablation import runner

    rows = [
        dataclasses.replace(
            plan([load_spec("query")], PROFILES["smoke"], [], tmp_path / "work")["query"][0], needs=None
        )
    ]  # (the warm start has its own test)
    row = rows[0]
    row.work_dir.mkdir(parents=True)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import fcntl, sys, time, pathlib\n"
                "d = pathlib.Path(sys.argv[1]); f = open(d / '.row.lock', 'w'); fcntl.flock(f, fcntl.LOCK_EX)\n"
                "print('locked', flush=True); time.sleep(1.5)\n"
                "(d / 'eval').mkdir(); (d / 'eval' / 'metrics.csv').write_text('mAP\\n0.5\\n')\n"
            ),
            str(row.work_dir),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "locked"
    trained, events = [], []
    monkeypatch.setattr(runner, "_run_row", lambda r, *a, **k: trained.append(r.key) or 0.0)
    runner.run({"query": rows}, 1, "cpu", lambda event, r, detail: events.append((event, detail)))
    holder.wait()
    assert trained == [] and events == [("cached", "finished by another smv2d process")]
    runner.run({"query": rows}, 1, "cpu", lambda *a: None)  # finished: nothing to do, no wait
    assert trained == []


def test_a_rows_children_end_with_their_parent_even_on_kill_9(tmp_path):
    import os
    import subprocess
    import sys
    import time

    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import os, subprocess, sys, time\n"
                "env = {**os.environ, 'SMV2D_PARENT_PID': str(os.getpid())}\n"
                "child = subprocess.Popen([sys.executable, '-c', 'from smv2d.cli.app import _die_with_parent; "
                "_die_with_parent(); print(1, flush=True); import time; time.sleep(60)'], env=env, stdout=subprocess.PIPE, text=True)\n"
                "child.stdout.readline(); print(child.pid, flush=True); time.sleep(60)\n"
            ),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    child = int(parent.stdout.readline())
    parent.send_signal(signal.SIGKILL)
    parent.wait()

    def alive(pid):  # a zombie (dead, not yet reaped by whoever adopted it) counts as ended
        try:
            return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.time() + 10
    while alive(child) and time.time() < deadline:
        time.sleep(0.05)
    if alive(child):
        os.kill(child, signal.SIGKILL)
        raise AssertionError("the child outlived its parent")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])  # Ctrl-C; a cluster's preemption, `kill`
def test_sigint_ends_an_ablation_with_how_to_resume(tmp_path, signum):
    import subprocess
    import sys
    import time

    if signum == signal.SIGINT and signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        pytest.skip("SIGINT is ignored in this process (a background job without job control): the child inherits that")

    work = tmp_path / "work"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "smv2d.cli.app",
            "ablate",
            "query",
            "--profile",
            "smoke",
            "--work-dir",
            str(work),
            "--report-dir",
            str(tmp_path / "r"),
            "--allow-dirty",  # a development tree
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while not list(work.glob("*/ablate.log")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signum)  # the parent only (a terminal's Ctrl-C would reach the children too)
    out, err = proc.communicate(timeout=180)  # a row left running would take minutes (train + eval)
    assert proc.returncode == 130, (out, err)
    assert "done" not in out, "a row kept training after the interrupt"  # its child was missed
    assert "interrupted:" in err and "run the same command again to resume" in err and "Traceback" not in err


def test_unwritable_report_and_out_folders_fail_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    for argv, option in (
        (
            [
                "ablate",
                "query",
                "--profile",
                "smoke",
                "--work-dir",
                str(tmp_path / "w"),
                "--report-dir",
                str(blocker / "reports"),
            ],
            "--report-dir",
        ),
        (["ladder", "--work-dir", str(tmp_path / "w"), "--report-dir", str(blocker / "r")], "--report-dir"),
        (["bench", "synth-cpu", "--out", str(blocker / "bench")], "--out"),
    ):
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 1 and f"{option} {blocker}" in err and "cannot write there" in err, err
        assert "unexpected" not in err
    assert not (tmp_path / "w").exists(), "no row was planned into a work dir"


@pytest.mark.parametrize("name", SPECS)
def test_every_claimed_ordering_holds_on_the_papers_own_numbers(name):
    """Each spec's claims are the paper's: its printed values are in the claimed order."""
    from smv2d.ablation.verdicts import holds

    spec = load_spec(name)
    assert len(spec.claims) >= 2
    for claim in spec.claims:
        values = {}
        for row in spec.rows:
            if row.paper:
                cell = row.paper[claim.metric]
                values[row.label] = float(str(cell).strip("~M")) if isinstance(cell, str) else float(cell)
        assert holds(claim, values[claim.better], values[claim.worse]), str(claim)


def test_paired_verdicts_decide_differences_equivalences_and_say_how_many_seeds_would_decide_the_rest():
    """The tables' rule: a paired t-test over shared seeds (Holm over the family), TOST within the margin."""
    from scipy import stats

    from smv2d.ablation.verdicts import decide, holm, paired_test

    def verdict(a, b, margin=0.5, inclusive=False, direction=True):
        return decide(
            [{**paired_test(a, b, margin), "margin": margin, "inclusive": inclusive, "direction": direction}]
        )[0]

    up = verdict([14.1, 14.5, 13.9], [12.5, 12.7, 12.6])
    assert up["verdict"] == "reproduced" and up["seeds"] == 3
    assert up["p_difference"] == pytest.approx(stats.ttest_rel([14.1, 14.5, 13.9], [12.5, 12.7, 12.6]).pvalue)
    assert up["ci"][0] > 0 and up["ci"][0] < up["difference"] < up["ci"][1]
    assert verdict([12.5, 12.7, 12.6], [14.1, 14.5, 13.9])["verdict"] == "reversed"
    assert verdict([14.1, 14.5, 13.9], [12.5, 12.7, 12.6], direction=False)["verdict"] == "reversed"  # a claimed <
    same = verdict([12.0, 12.2, 11.9], [12.1, 12.0, 12.0])  # differences -0.1, 0.2, -0.1: within +-0.5
    assert same["verdict"] == "equivalent" and same["p_equivalence"] < 0.05
    assert verdict([12.0, 12.2, 11.9], [12.1, 12.0, 12.0], inclusive=True)["verdict"] == "reproduced (equivalent)"
    assert verdict([12.0, 12.2, 11.9], [12.1, 12.0, 12.0], margin=None)["verdict"] == "undecided"  # no margin
    noisy = verdict([14.0, 12.0, 13.0], [12.0, 13.0, 11.5])  # differences 2, -1, 1.5
    assert noisy["verdict"] == "undecided" and 3 < noisy["seeds_needed"] <= 50
    assert verdict([14.0], [12.0])["verdict"].startswith("undecided (1 paired seed(s)")
    assert verdict([], [])["verdict"] == "not measured"
    assert holm([0.01, 0.04, None, 0.03]) == pytest.approx([0.03, 0.06, None, 0.06])
    # Holm over a family: the same difference decided alone is not decided among 16 claims
    weak = paired_test([13.0, 13.6, 13.0], [12.5, 12.6, 12.4], 0.5)  # p 0.044
    alone = decide([{**weak, "margin": 0.5, "inclusive": False, "direction": True}])[0]
    family = decide([{**weak, "margin": 0.5, "inclusive": False, "direction": True}] + [dict(same) for _ in range(15)])
    assert alone["verdict"] == "reproduced" and family[0]["verdict"] == "undecided" and family[0]["family"] == 16


def test_reports_end_with_a_verdict_per_claim_and_the_index_summarises_them(tmp_path):
    from smv2d.ablation.runner import plan as make_plan
    from smv2d.ablation.verdicts import seed_noise, verdicts
    from smv2d.report.ablation import VERDICTS_BEGIN, update_index, write_report

    spec = load_spec("fusion")
    rows = make_plan([spec], PROFILES["synthetic"], [], tmp_path)["fusion"]
    # every row a claim compares runs the profile's three seeds, paired by seed with the other rows'
    assert {label: sorted(r.seed for r in rows if r.row.label == label) for label in spec.claimed_rows} == {
        label: [0, 1, 2] for label in ("avg-fusion", "attn-fusion", "statistic-gating")
    }
    maps = {"avg-fusion": [8.0, 8.5, 8.2], "attn-fusion": [11.0, 11.6, 11.1], "statistic-gating": [13.0, 12.0, 14.0]}
    results = {r.key: {"mAP": maps[r.row.label][r.seed] / 100, "NDS": 0.2} for r in rows}
    noise = seed_noise(rows, results, spec.metrics)
    assert noise["mAP"] == pytest.approx(1.0) and noise["NDS"] == pytest.approx(0.0)
    found = verdicts(spec, rows, results, noise)
    # statistic >= attn: +1.77 with a spread of 0.7 over 3 seeds; attn > avg: +3.0 on every seed; NDS identical
    assert [v["verdict"] for v in found] == ["undecided", "reproduced", "equivalent"]
    assert found[0]["seeds_needed"] and found[1]["a"] == pytest.approx(11.233, abs=1e-3)
    for r in rows:
        results[r.key]["trained_at_commit"] = "abc123" if r.row.is_base else "def456"
    described = dataclasses.replace(spec, description="Why the avg row is no baseline here.")
    provenance = {"commit": "x", "profile": "synthetic: t"}
    md = write_report(described, rows, results, provenance, tmp_path, noise, found)[0].read_text()
    assert "Why the avg row is no baseline here." in md
    assert "| rows trained at commit | abc123, def456 |" in md  # the rows' own commits, not the report's
    assert "## Verdicts on the paper's orderings" in md
    line = next(x for x in md.splitlines() if x.startswith("- mAP: attn-fusion > avg-fusion"))
    assert "**reproduced** (11.23 vs 8.23, seeds 0, 1, 2; difference +3.00 [+2.75, +3.25]" in line, line
    assert (
        "rule: paired t-test over shared seeds, Holm over 3 claims, alpha 0.05; equivalent if TOST within +-0.5" in line
    )
    assert "would be decided with" in next(x for x in md.splitlines() if x.startswith("- mAP: statistic-gating"))
    assert "sample standard deviation" in md
    text = update_index(tmp_path, [(spec, "synthetic", found)]).read_text()
    assert VERDICTS_BEGIN in text and text.count("[Table V](fusion.md)") == 3
    assert "| +3.00 [+2.75, +3.25] | 3 | **reproduced** | synthetic |" in text
    query = load_spec("query")
    other = [{**found[0], "claim": str(c)} for c in query.claims]
    text = update_index(tmp_path, [(query, "synthetic", other)]).read_text()  # another table's rows are kept
    assert text.count("[Table V](fusion.md)") == 3 and text.count("[Table IV](query.md)") == 4
    assert text.index("[Table IV](query.md)") < text.index("[Table V](fusion.md)")
    text = update_index(tmp_path, [(spec, "synthetic", found[:1])]).read_text()  # a table's rows are replaced
    assert text.count("[Table V](fusion.md)") == 1 and text.count("[Table IV](query.md)") == 4


def test_a_row_flagged_noise_measures_the_tables_noise_instead_of_the_default_row(tmp_path):
    from smv2d.ablation.verdicts import seed_noise, verdicts
    from smv2d.report.ablation import write_report

    spec = load_spec("detector")
    assert [r.label for r in spec.rows if r.measures_noise] == ["YOLOX 704x256"]
    assert [r.label for r in load_spec("fusion").rows if r.measures_noise] == ["statistic-gating"]  # the default
    rows = plan([spec], PROFILES["synthetic"], [], tmp_path)["detector"]
    assert sorted(r.seed for r in rows if r.row.label == "YOLOX 704x256") == [0, 1, 2]
    unclaimed = [r.label for r in spec.rows if r.label not in spec.claimed_rows]
    assert all(r.seed == 0 for r in rows if r.row.label in unclaimed)  # rows no claim compares train once
    maps = {"YOLOX 704x256": [1.0, 2.0, 3.0], "YOLOX 1600x640": [6.0, 7.0, 8.5], "Faster-RCNN 1600x640": [5.0] * 3}
    results = {
        r.key: {"mAP": maps.get(r.row.label, [0.0] * 3)[r.seed] / 100, "NDS": 0.1, "FPS": 1.0 + r.seed} for r in rows
    }
    noise = seed_noise(rows, results, spec.metrics)
    assert noise["mAP"] == pytest.approx(1.0)  # YOLOX 704x256's seeds 1, 2, 3
    found = {v["claim"]: v for v in verdicts(spec, rows, results, noise)}
    low = found["mAP: YOLOX 1600x640 > YOLOX 704x256"]
    assert low["b"] == pytest.approx(2.0) and low["seeds"] == 3 and low["verdict"] == "reproduced"  # +5, +5, +5.5
    provenance = {"commit": "x", "profile": "synthetic: t"}
    md = write_report(spec, rows, results, provenance, tmp_path, noise, list(found.values()))[0].read_text()
    assert "Seed noise (the YOLOX 704x256 row trained with seeds 0, 1, 2" in md


def test_probes_cross_their_knob_with_their_arms():
    spec = load_spec("probe_moving")
    assert spec.knob == "data.world_moving_fraction" and len(spec.rows) == len(spec.values) * len(spec.arms) == 15
    assert [r.label for r in spec.rows if r.is_base] == ["world_moving_fraction=0.5 / mixed"]
    assert spec.gains == (("mixed", "mono"), ("mixed, ego-only warp", "mono"))
    rows = plan([spec], PROFILES["synthetic"], [], Path("w"))["probe_moving"]
    cfgs = {(r.cfg.data.world_moving_fraction, r.cfg.model.query, r.cfg.model.motion_compensation) for r in rows}
    assert len(cfgs) == 15 and len({r.key for r in rows}) == 17  # + two noise seeds of the base row
    ego = load_spec("probe_ego_speed")
    assert 0.0 in ego.values  # a parked ego: no temporal baseline


def test_probe_gain_verdicts_decide_at_twice_the_noise_of_a_difference():
    from smv2d.ablation.verdicts import gain_verdicts

    spec = load_spec("probe_moving")
    frame = pd.DataFrame({"world_moving_fraction": spec.values})
    for m in spec.metrics:
        frame[f"{m} gain mixed - mono"] = [4.0, 3.0, 1.0, -0.5, -1.2]
        frame[f"{m} gain mixed, ego-only warp - mono"] = [0.5, 0.5, 0.5, 0.5, 0.5]
    lines = gain_verdicts(spec, frame, {"mAP": 0.4})  # a gain's bar: 2 x sqrt2 x 0.4 = 1.13
    by = {line.split(": **")[0]: line.split("**")[1] for line in lines if "**" in line}
    assert by["- mAP, mixed - mono at world_moving_fraction = 0.0"] == "positive"
    assert by["- mAP, mixed - mono at world_moving_fraction = 0.75"] == "within the noise"
    assert by["- mAP, mixed - mono at world_moving_fraction = 1.0"] == "negative"
    assert by["- mAP, mixed - mono from world_moving_fraction = 0.0 to 1.0"] == "falls"
    assert by["- mAP, mixed, ego-only warp - mono from world_moving_fraction = 0.0 to 1.0"] == "within the noise"
    assert "- NDS, mixed - mono: no seed noise measured, no verdict" in lines


@pytest.mark.parametrize(
    "values, gains, extra, message",
    [
        ("[0.0, 4.0]", "mixed - mono", "", r"values: .*must include the base preset's data.world_ego_speed = 8.0"),
        ("[8.0]", "mixed - mono", "", r"values: .*at least two values"),
        ("[8.0, -1.0]", "mixed - mono", "", r"knob: .*world_ego_speed.*must be in \[0, 40\] m/s"),
        ("[8.0, 4.0]", "mixed - fixed", "", r"gains: 'mixed - fixed'.*arms \['mixed', 'mono'\]"),
        ("[8.0, 4.0]", "mixed - mono", "colour = 1\n", r"unknown key.*colour"),
    ],
)
def test_bad_probes_name_the_file_and_field(tmp_path, values, gains, extra, message):
    path = tmp_path / "probe.toml"
    path.write_text(
        f'probe = "p"\ntitle = "t"\nbase = "synth-cpu"\nmetrics = ["mAP"]\nknob = "data.world_ego_speed"\n'
        f'values = {values}\ngains = ["{gains}"]\n{extra}'
        'arms = [{ label = "mixed", set = [] }, { label = "mono", set = ["model.query=mono"] }]\n'
    )
    with pytest.raises(ConfigError, match=message):
        load_spec(path)


def test_probe_ego_speed_smoke_writes_its_report(tmp_path, capsys):
    """CI's smoke run of a probe: every ego speed trains both arms on its own world, the report has a row per
    speed with the gain, the plot, and the index lists it after the paper's tables."""
    work, reports = tmp_path / "work", tmp_path / "reports"
    shipped = Path(__file__).resolve().parents[1] / "ablations" / "probe_ego_speed.toml"
    spec = tmp_path / "spec" / "probe_ego_speed.toml"  # the shipped probe at two of its speeds (the suite's time)
    spec.parent.mkdir()
    spec.write_text(shipped.read_text().replace("values = [0.0, 4.0, 8.0, 12.0]", "values = [0.0, 8.0]"))
    ablate(str(spec), "smoke", work_dir=work, report_dir=reports, jobs=2, progress=False, allow_dirty=True)
    assert "Probe (ours): Stereo gain" in capsys.readouterr().out
    md = (reports / "probe_ego_speed.md").read_text()
    assert "## Provenance" in md and "smoke" in md and "mAP gain mixed - mono" in md
    csv = pd.read_csv(reports / "probe_ego_speed.csv")
    assert sorted(set(csv["value"])) == [0.0, 8.0] and set(csv["arm"]) == {"mixed", "mono"}
    assert pd.to_numeric(csv["ours_mAP"]).notna().all()
    worlds = csv.groupby("value")["dataset"].nunique()
    assert (worlds == 1).all() and csv["dataset"].nunique() == 2  # both arms on one world per speed, a world per speed
    assert (reports / "figures" / "probe_ego_speed.png").stat().st_size > 10_000
    assert (csv[csv["value"] == 0.0]["NDS"] > 0).all()  # the parked ego still sees objects
    verdicts = md.split("## Verdicts on the gains", 1)[1].split("##", 1)[0]  # the smoke profile measures no noise
    assert [line for line in verdicts.splitlines() if line.startswith("- ")] == [
        "- mAP, mixed - mono: no seed noise measured, no verdict",
        "- NDS, mixed - mono: no seed noise measured, no verdict",
    ]
    index = (reports / "README.md").read_text()
    assert "[Probe (ours): Stereo gain" in index
    ablate(str(spec), "smoke", work_dir=work, report_dir=reports, collect=True, progress=False, allow_dirty=True)
    rebuilt = (reports / "probe_ego_speed.md").read_text()
    assert "--collect: rebuilt from finished rows" in rebuilt
    assert rebuilt.split("## Table", 1)[1] == md.split("## Table", 1)[1]  # the same rows, the same report below


def test_a_dirty_tree_writes_no_report_row_unless_allowed_and_then_marks_it(tmp_path, monkeypatch):
    """A report row must name the code it ran: a dirty tree is refused before any row trains, and rows trained
    from a dirty tree are refused at --collect; --allow-dirty writes them marked '(dirty tree)'."""
    import smv2d.ablation.ablate as ablate_module
    from smv2d.ablation.runner import AblationError
    from smv2d.ablation.spec import load_specs
    from smv2d.report.ablation import table_frame

    work, reports = tmp_path / "work", tmp_path / "reports"
    monkeypatch.setattr(ablate_module, "git_commit", lambda: "0123abcd+dirty")
    with pytest.raises(AblationError, match=r"uncommitted changes .*0123abcd\+dirty.*--allow-dirty"):
        ablate("query", "smoke", work_dir=work, report_dir=reports, progress=False)
    assert not list(work.glob("*/")) and not list(reports.glob("*.md")), "nothing planned or written"

    monkeypatch.setattr(ablate_module, "git_commit", lambda: "0123abcd")
    dirty = {"mAP": 1.0, "NDS": 2.0, "trained_at_commit": "fedc9876+dirty"}
    monkeypatch.setattr(ablate_module, "read_result", lambda row: dirty)
    with pytest.raises(AblationError, match=r"trained from a dirty tree \(query: fixed 300.*--allow-dirty"):
        ablate("query", "smoke", work_dir=work, report_dir=reports, collect=True, progress=False)
    assert not (reports / "query.md").exists()

    spec = load_specs("query")[0]
    rows = plan([spec], PROFILES["smoke"], [], work)[spec.name]
    labels = table_frame(spec, rows, {r.key: dirty for r in rows})[spec.label_columns[0]]
    assert all(label.endswith(" (dirty tree)") for label in labels)
    clean = {**dirty, "trained_at_commit": "fedc9876"}
    assert not table_frame(spec, rows, {r.key: clean for r in rows})[spec.label_columns[0]].str.contains("dirty").any()


def test_every_table_row_has_the_cues_its_label_names_and_lacks_the_others():
    """Tables VI and VII, resolved as the synthetic profile runs them: each row's matching cues and stereo cost are
    what its label says (no centre-distance cost in the paper's matching rows; one cost family in both regions)."""
    from smv2d.ablation.spec import load_specs
    from smv2d.model.build import stereo_config, temporal_stereo_modules

    def resolved(name):
        spec = load_specs(name)[0]
        rows = plan([spec], PROFILES["synthetic"], [], Path("w"))[spec.name]
        return {r.row.label: r.cfg.model for r in rows if not r.is_noise}

    masm_cues = {}
    for label, m in resolved("matching").items():
        masm, _, _ = temporal_stereo_modules(m, (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0))
        masm_cues[label] = (
            masm.matching,
            hasattr(masm, "mln"),  # a motion code in the motion-aware LN (2D box or 3D motion)
            masm.distance_cost,
            masm.current_position,
        )
    assert masm_cues == {
        "appearance-only": ("appearance", False, False, False),
        "2D motion modeling": ("motion2d", True, False, False),
        "3D motion modeling": ("motion3d", True, False, False),
        "3D + distance (ours)": ("motion3d", True, True, True),
    }
    costs = {}
    for label, m in resolved("region").items():
        stereo = stereo_config(m)
        costs[label] = (stereo.region, stereo.pixels, stereo.zncc_logits, stereo.zncc_only)
    assert costs == {"RoI center": ("center", False, False, False), "entire RoI": ("roi", False, False, False)}
