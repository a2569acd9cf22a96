"""`smv2d ladder`: the temporal-stereo oracle ladder (ours; not a table of the paper).

From both oracles (GT matching and a GT-depth prior with 10 % noise), to one, to none (our switches),
each of our switches taken out in turn, the paper-faithful variant, the released code's variant, and
mono queries as the reference: every rung trained and evaluated with the same schedule through
`smv2d train` / `smv2d eval` (the ablation runner: cached by config hash, resumable), reported with mAP /
NDS and the eval's temporal-stereo diagnostics in ``reports/stereo_ladder.md`` / ``.csv`` and a plot.
The rows marked for noise are trained with every seed given; the report prints half their spread.
A run whose configuration key is already in the report's CSV (finished) is not trained again: the report
keeps its measured row (delete the CSV row to retrain it).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shlex
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pandas as pd

from smv2d.ablation.runner import (
    AblationError,
    PlannedRow,
    config_diff,
    config_key,
    read_result,
    run,
    write_row_configs,
)
from smv2d.ablation.spec import SpecRow
from smv2d.config import apply_overrides, get_preset
from smv2d.config.presets import OUR_STEREO, RELEASED_CODE
from smv2d.config.schema import ModelConfig
from smv2d.engine.checkpoint import git_commit
from smv2d.errors import ConfigError
from smv2d.report.metrics import ORACLE_WORDING, _fmt, _markdown, oracle_title_suffix
from smv2d.utils.io import atomic_path, atomic_write_text, check_writable


def _text(v: Any) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


OURS = {"model.detach_matching": "true", "model.prior_validity": "true", **{k: _text(v) for k, v in OUR_STEREO.items()}}
"""Our switches as the CPU preset sets them (docs/user-guide.md#fields-beyond-the-paper-ours); each rung below states
all of them."""
OFF = {k: _text(getattr(ModelConfig(), k.split(".", 1)[1])) for k in (*OUR_STEREO, "model.stereo_isolated")}
"""The same switches at their defaults: the paper's behaviour (and synth-cpu-stereo's isolation of the branch off,
which needs the gate loss that OFF turns off)."""
NO_ORACLE = {"model.oracle_matching": "false", "model.oracle_prior_noise": "-1.0"}


def _sets(*parts: dict[str, Any]) -> tuple[str, ...]:
    merged: dict[str, Any] = {}
    for p in parts:
        merged.update(p)
    return tuple(f"{k}={v}" for k, v in merged.items())


def _released() -> dict[str, str]:
    return {k: _text(v) for k, v in RELEASED_CODE.items()}


RUNGS: list[tuple[str, str, tuple[str, ...], bool]] = [
    # (label, what it is, overrides on the preset, trained with every noise seed)
    (
        "both oracles",
        "GT matching + GT-depth prior (10 % noise), our switches",
        _sets(OURS, NO_ORACLE, {"model.oracle_matching": "true", "model.oracle_prior_noise": "0.1"}),
        False,
    ),
    ("oracle matching", "GT matching, our switches", _sets(OURS, NO_ORACLE, {"model.oracle_matching": "true"}), False),
    (
        "oracle prior",
        "GT-depth prior (10 % noise), learnt matching, our switches",
        _sets(OURS, NO_ORACLE, {"model.oracle_prior_noise": "0.1"}),
        False,
    ),
    (
        "oracle velocity",
        "GT velocities for the motion compensation (prior and warp), learnt matching, our switches",
        _sets(OURS, NO_ORACLE, {"model.motion_velocity": "oracle"}),
        False,
    ),
    (
        "ours",
        "no oracle: supervised matching (+ position, centre distance), depth loss, motion compensation, "
        "4 m window spanning prior and mono, argmax prior, ZNCC plane sweep (RoI-pooled, expectation), mono (u, v), "
        "gate loss + sweep statistics",
        _sets(OURS, NO_ORACLE),
        True,
    ),
    (
        "temporal prior only",
        "ours without the plane sweep: the stereo depth is eq. 12's prior from the matched previous object "
        "(model.stereo_sweep = false), so the rung beside ours shows what the cost volume adds over the association",
        _sets(OURS, NO_ORACLE, {"model.stereo_sweep": "false"}),
        False,
    ),
    (
        "ours - supervised matching",
        "without the matching loss",
        _sets(OURS, NO_ORACLE, {"model.matching_loss_weight": "0.0"}),
        False,
    ),
    (
        "ours - matching position",
        "the current side of eq. 7 without the mono position",
        _sets(OURS, NO_ORACLE, {"model.matching_position": "false"}),
        False,
    ),
    (
        "ours - depth loss",
        "without the stereo-depth loss",
        _sets(OURS, NO_ORACLE, {"model.stereo_depth_loss_weight": "0.0"}),
        False,
    ),
    (
        "ours - motion compensation",
        "static-world prior and warp",
        _sets(OURS, NO_ORACLE, {"model.motion_compensation": "false"}),
        False,
    ),
    ("ours - min window", "no 4 m minimum width", _sets(OURS, NO_ORACLE, {"model.stereo_min_window": "0.0"}), False),
    (
        "ours - mono in the window",
        "the window around the temporal prior only (eq. 13)",
        _sets(OURS, NO_ORACLE, {"model.stereo_window": "prior"}),
        False,
    ),
    (
        "ours - argmax prior",
        "eq. 9's weighted prior centre",
        _sets(OURS, NO_ORACLE, {"model.stereo_prior": "weighted"}),
        False,
    ),
    ("ours - mono (u, v)", "eq. 15 at the RoI centre", _sets(OURS, NO_ORACLE, {"model.stereo_lift": "center"}), False),
    (
        "ours - pixel cost",
        "the learned-feature cost only (cosine, 3D CNN)",
        _sets(
            OURS,
            NO_ORACLE,
            {"model.stereo_pixels": "false", "model.stereo_zncc_logits": "false", "model.stereo_zncc_only": "false"},
        ),
        False,
    ),
    (
        "ours - ZNCC only",
        "the paper's 3D CNN regulariser on the cosine and pixel costs, the ZNCC as a skip",
        _sets(OURS, NO_ORACLE, {"model.stereo_zncc_only": "false"}),
        False,
    ),
    (
        "ours - RoI pooling",
        "the per-pixel depth distributions, averaged after the readout",
        _sets(OURS, NO_ORACLE, {"model.stereo_roi_pooling": "false"}),
        False,
    ),
    (
        "ours - expectation readout",
        "the paper's argmax readout (straight-through gradient)",
        _sets(OURS, NO_ORACLE, {"model.stereo_depth_readout": "argmax"}),
        False,
    ),
    (
        "ours - gate loss",
        "the gate learnt from the detection loss only",
        _sets(OURS, NO_ORACLE, {"model.gate_loss_weight": "0.0"}),
        False,
    ),
    (
        "ours - sweep statistics",
        "the gate reads the paper's five match statistics only",
        _sets(OURS, NO_ORACLE, {"model.gate_stereo_confidence": "false"}),
        False,
    ),
    (
        "ours, bf16 image stage",
        "ours with the speed switch model.image_bf16 (backbone + FPN under bfloat16 autocast)",
        _sets(OURS, NO_ORACLE, {"model.image_bf16": "true"}),
        True,
    ),
    (
        "ours + full-image ZNCC",
        "the ZNCC on a 14 x 14 grid sampled in the full images instead of the 7x7 RoI crops",
        _sets(OURS, NO_ORACLE, {"model.stereo_zncc_image": "14"}),
        False,
    ),
    (
        "paper + fixes",
        "the paper's method with the bug fixes (detach off, eq. 20 effective), none of our switches",
        _sets(OURS, OFF, NO_ORACLE, {"model.detach_matching": "false"}),
        False,
    ),
    (
        "paper-faithful",
        "the paper's method as written: trained matching, the literal eq. 20 rule",
        _sets(OURS, OFF, NO_ORACLE, {"model.detach_matching": "false", "model.prior_validity": "false"}),
        False,
    ),
    (
        "released code",
        "the released code's behaviours (docs/reference.md#released-code-vs-paper), the literal eq. 20 rule",
        _sets(OURS, OFF, NO_ORACLE, _released(), {"model.prior_validity": "false"}),
        False,
    ),
    (
        "mono queries",
        "MV2D's mono prior only (the reference; reads no history, so the stereo switches are off)",
        _sets(OURS, OFF, NO_ORACLE, {"model.query": "mono"}),
        True,
    ),
    (
        "mono queries, bf16 image stage",
        "mono queries with the speed switch model.image_bf16",
        _sets(OURS, OFF, NO_ORACLE, {"model.query": "mono", "model.image_bf16": "true"}),
        True,
    ),
]

COLUMNS = [
    ("mAP", "mAP"),
    ("NDS", "NDS"),
    ("matching top-1", "matching_top1_accuracy"),
    ("dummy AUC (new objects)", "new_object_dummy_auc"),
    ("history rate", "history_rate"),
    ("window hit (correct history)", "window_hit_rate_correct_history"),
    ("median err mono, correct hist. (m)", "median mono"),
    ("median err prior, correct hist. (m)", "median prior"),
    ("median err stereo, correct hist. (m)", "median stereo"),
    ("median err fused, all (m)", "median fused all"),
    ("gate c: stereo closer", "mean_c_stereo_closer"),
    ("gate c: mono closer", "mean_c_mono_closer"),
]


def plan_ladder(
    preset: str,
    overrides: list[str],
    seeds: list[int],
    work_root: Path,
    only: list[str] | None = None,
    skip_invalid: bool = False,
) -> list[PlannedRow]:
    """The rungs' runs (those of ``only``, else every rung); ``skip_invalid``: leave out the rungs whose overrides
    make an invalid config of this preset instead of raising (the report's list beside an ``only`` run)."""
    start = apply_overrides(get_preset(preset), overrides)
    labels = [label for label, _, _, _ in RUNGS]
    unknown = [o for o in only or [] if o not in labels]
    if unknown:
        raise ConfigError(f"unknown rung(s) {unknown}; valid rungs: {', '.join(labels)}")
    rows = []
    for label, what, sets, noisy in RUNGS:
        if only and label not in only:
            continue
        try:
            cfg = apply_overrides(start, list(sets))
        except ConfigError:
            if only or not skip_invalid:
                raise
            continue  # (the report's list of every rung: a rung this preset cannot build, e.g. isolation without
            # the gate loss on synth-cpu-stereo, is left out)
        for n, seed in enumerate(seeds if noisy else seeds[:1]):
            seeded = apply_overrides(cfg, [f"train.seed={seed}"])
            key = config_key(seeded)
            seeded = dataclasses.replace(seeded, name=f"ladder-{key}")
            rows.append(
                PlannedRow(
                    "stereo_ladder",
                    SpecRow(label, sets, {"what": what}, label == "ours"),
                    seed,
                    seeded,
                    preset,
                    tuple(config_diff(get_preset(preset), seeded)),
                    key,
                    work_root / key,
                    tuple(o for o in config_diff(start, seeded) if not o.startswith("name=")),
                    is_noise=n > 0,
                )
            )
    return rows


def committed_runs(report_dir: Path) -> dict[str, dict[str, Any]]:
    """The finished runs of an earlier ``stereo_ladder.csv`` by configuration key (seed included): a rung whose
    key is unchanged is the same configuration, so a fresh work dir need not train it again. Each keeps its
    ``trained_at_commit``; the report marks where its values came from."""
    path = Path(report_dir) / "stereo_ladder.csv"
    if not path.is_file():
        return {}
    frame = pd.read_csv(path)
    if "key" not in frame or "status" not in frame:
        return {}
    done = frame[frame["status"] == "finished"].astype(object).where(frame.notna(), None)
    return {str(r["key"]): r for r in done.to_dict("records")}


def row_values(row: PlannedRow, committed: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """mAP / NDS and the diagnostics of a finished rung (empty where unfinished): from its work dir, else from
    the committed report's run of the same configuration key (``source`` says which)."""
    res = read_result(row)
    if res is None:
        old = (committed or {}).get(row.key)
        if old is None:
            return {}
        values = {k: old.get(c) for c, k in COLUMNS}
        return {
            **values,
            "wall_s": old.get("wall_s"),
            "trained_at_commit": old.get("trained_at_commit"),
            "source": "report csv",
        }
    out = {
        "mAP": res.get("mAP"),
        "NDS": res.get("NDS"),
        "wall_s": res.get("wall_s"),
        "trained_at_commit": res.get("trained_at_commit"),
        "source": "work dir",
    }
    summary = row.work_dir / "eval" / "metrics_summary.json"
    diag = json.loads(summary.read_text()).get("diagnostics", {}) if summary.is_file() else {}
    out.update({k: v for k, v in diag.items() if not isinstance(v, (dict, list))})
    out.update(diag.get("gate") or {})
    table = {r["subset"]: r for r in diag.get("depth_errors_m", [])}
    good = table.get("correct history", {})
    out.update({k: good.get(k) for k in ("median mono", "median prior", "median stereo")})
    out["median fused all"] = table.get("all RoIs", {}).get("median fused")
    return out


def _mean_sd(values: list[float]) -> tuple[float, float]:
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not v:
        return float("nan"), float("nan")
    m = sum(v) / len(v)
    return m, (max(v) - min(v)) / 2 if len(v) > 1 else float("nan")


def ladder_frame(
    rows: list[PlannedRow], committed: dict[str, dict[str, Any]] | None = None
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The report's table (one line per rung: the mean over its seeds, with half the spread of mAP) and the
    per-run CSV frame."""
    runs = []
    for r in rows:
        v = row_values(r, committed)
        runs.append(
            {
                "rung": r.row.label,
                "seed": r.seed,
                "noise_run": r.is_noise,
                "key": r.key,
                "status": "finished" if v else "missing",
                **{c: v.get(k) for c, k in COLUMNS},
                "wall_s": v.get("wall_s"),
                "trained_at_commit": v.get("trained_at_commit"),
                "source": v.get("source"),
                "overrides": " ".join(r.row_diff),
            }
        )
    per_run = pd.DataFrame(runs)
    table = []
    for label, what, _, _ in RUNGS:
        sub = per_run[per_run["rung"] == label]
        rec: dict[str, Any] = {"rung": label, "what": what, "seeds": ",".join(str(s) for s in sub["seed"])}
        for c, _ in COLUMNS:
            m, sd = _mean_sd(sub[c].tolist())
            scale = 100 if c in ("mAP", "NDS") else 1
            rec[c] = None if math.isnan(m) else round(scale * m, 2 if scale == 100 else 3)
            if c == "mAP" and len(sub) > 1:
                rec["mAP +-"] = None if math.isnan(sd) else round(100 * sd, 2)
        table.append(rec)
    frame = pd.DataFrame(table)
    cols = ["rung", "what", "seeds", "mAP", "mAP +-"] + [c for c, _ in COLUMNS if c != "mAP"]
    return frame[[c for c in cols if c in frame]], per_run


def plot(frame: pd.DataFrame, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    x = range(len(frame))
    labels = frame["rung"].tolist()
    err = frame["mAP +-"].astype(float).fillna(0.0) if "mAP +-" in frame else None
    axes[0].bar(x, frame["mAP"].astype(float).fillna(0.0), yerr=err, capsize=3, color="#4c72b0")
    axes[0].set_ylabel("mAP (%)")
    axes[0].set_title("mAP (error bars: half the seed spread)")
    axes[1].bar(x, frame["matching top-1"].astype(float).fillna(0.0), color="#55a868")
    axes[1].set_ylim(0, 1)
    axes[1].set_title("matching top-1 (objects in both frames)")
    for k, (col, colour) in enumerate(
        [
            ("median err mono, correct hist. (m)", "#dd8452"),
            ("median err prior, correct hist. (m)", "#8172b3"),
            ("median err stereo, correct hist. (m)", "#4c72b0"),
        ]
    ):
        axes[2].bar(
            [i + (k - 1) * 0.27 for i in x],
            frame[col].astype(float).fillna(0.0),
            width=0.27,
            color=colour,
            label=col.split(",")[0].replace("median err ", ""),
        )
    axes[2].set_title("median depth error, RoIs with a correct history (m)")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.set_xticks(list(x), labels, rotation=40, ha="right", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def write_report(
    rows: list[PlannedRow],
    provenance: dict[str, Any],
    out_dir: Path,
    committed: dict[str, dict[str, Any]] | None = None,
) -> tuple[Path, Path, Path]:
    """``committed``: the finished runs of the earlier CSV (default: read from ``out_dir``)."""
    out_dir = Path(out_dir)
    committed = committed_runs(out_dir) if committed is None else committed
    frame, per_run = ladder_frame(rows, committed)
    finished = [r for r in rows if read_result(r)]
    first = read_result(finished[0]) if finished else {}
    prov = {
        **provenance,
        "dataset": _fmt(first.get("dataset")),
        "detector": _fmt(first.get("detector")),
        "device": _fmt(first.get("device")),
    }
    lines = [
        "# Temporal-stereo oracle ladder (ours; not a table of the paper)"
        + oracle_title_suffix(read_result(r).get("detector") for r in finished),
        "",
        "Every rung is the same network and schedule (the preset below), trained and evaluated here; only the "
        "overrides in the CSV differ. Oracles are upper bounds that read the GT at train and val time. The "
        "diagnostics are those of `smv2d eval` (docs/user-guide.md#temporal-stereo-diagnostics): RoIs overlapping "
        'a GT box; "correct history" = the object was among the previous RoIs, the top-1 match is it and '
        "the RoI was given history. Depth errors are medians of |camera depth - GT|, in metres. The commit of this "
        "report is below; the commit each run was trained at is the CSV's `trained_at_commit`.",
        "",
        "## Provenance",
        "",
        _markdown(pd.DataFrame({"Field": list(prov), "Value": [_fmt(v) for v in prov.values()]})),
        "",
    ]
    if prov["detector"] == "oracle":
        lines += [f"The 2D stage is the {ORACLE_WORDING} in every rung: 3D-only numbers.", ""]
    if "synth" in prov["dataset"].lower():
        lines += [
            "**Measured on the synthetic world: not comparable with the paper's numbers (the paper has no "
            "such ladder).**",
            "",
        ]
    lines += ["## Ladder", "", _markdown(frame.astype(object).where(frame.notna(), None)), ""]
    reused = per_run[per_run["source"] == "report csv"]
    if len(reused):
        lines += [
            f"{len(reused)} run(s) ({', '.join(sorted(set(reused['rung'])))}) were not in the work dir: their "
            "values are the earlier report's run of the same configuration key (the CSV's `source` and "
            "`trained_at_commit` say which).",
            "",
        ]
    noisy = per_run[per_run["rung"].isin([label for label, _, _, n in RUNGS if n])]
    if len(noisy) > 2:
        lines += [
            "mAP of the rungs trained with several seeds is their mean; `mAP +-` is half the spread (max - min) / 2. "
            "Differences under about twice that are not meaningful.",
            "",
        ]
    figure = plot(
        frame,
        out_dir / "figures" / "stereo_ladder.png",
        f"stereo ladder, {prov.get('preset', '')}, commit {prov.get('commit', '')}",
    )
    lines += [f"![stereo ladder](figures/{figure.name})", ""]
    md = atomic_write_text(out_dir / "stereo_ladder.md", "\n".join(lines))
    csv = atomic_write_text(out_dir / "stereo_ladder.csv", per_run.to_csv(index=False))
    return md, csv, figure


def ladder(
    preset: str = "synth-cpu",
    overrides: list[str] | None = None,
    seeds: list[int] | None = None,
    work_dir: Path | None = None,
    report_dir: Path = Path("reports"),
    jobs: int = 1,
    device: str = "auto",
    dry_run: bool = False,
    collect: bool = False,
    console=None,
    only: list[str] | None = None,
) -> dict[str, Any]:
    from rich.console import Console

    console = console or Console()
    seeds = list(seeds or [0, 1, 2])
    work_root = Path(work_dir or Path("work_dirs") / "ladder")
    rows = plan_ladder(preset, list(overrides or []), seeds, work_root, only)
    every_rung = plan_ladder(preset, list(overrides or []), seeds, work_root, skip_invalid=True) if only else rows
    committed = committed_runs(report_dir)
    if dry_run:
        for r in rows:
            console.print(
                f"- {r.row.label} seed {r.seed} [{r.key}]: {' '.join(r.row_diff) or '(the preset)'}",
                highlight=False,
                markup=False,
                soft_wrap=True,
            )
        return {"rows": rows}
    check_writable(report_dir, "--report-dir")  # before any rung trains
    if not collect:
        check_writable(work_root, "--work-dir")
    start = time.perf_counter()
    failures: list[AblationError] = []
    if not collect:
        plans = {"stereo_ladder": [r for r in rows if r.key not in committed or read_result(r)]}
        write_row_configs(plans)

        def on_update(event: str, row, detail: str) -> None:
            console.print(f"{event:>6}  {row.row.label} seed {row.seed}  {detail}", highlight=False, markup=False)

        failures = run(plans, jobs, device, on_update)
    command = "smv2d " + shlex.join(sys.argv[1:]) if Path(sys.argv[0]).name == "smv2d" else "smv2d ladder"
    provenance = {
        "commit": git_commit(),
        "command": command,
        "preset": preset,
        "overrides": " ".join(overrides or []) or "-",
        "seeds of the noise rungs": ", ".join(map(str, seeds)),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "wall time of this invocation (min)": round((time.perf_counter() - start) / 60, 2),
        "work dir": str(work_root),
    }
    paths = write_report(
        every_rung, provenance, report_dir, committed
    )  # --only trains some rungs; the report keeps all
    console.print(f"wrote {paths[0]}, {paths[1]}, {paths[2]}", highlight=False)
    missing = [f"{r.row.label} seed {r.seed}" for r in rows if read_result(r) is None and r.key not in committed]
    if failures or missing:
        detail = "; ".join(str(f) for f in failures) or f"not finished: {', '.join(missing)}"
        raise AblationError(
            f"{len(missing)} rung(s) have no results ({detail}); run the same command again "
            "to retry them (finished rungs are cached)."
        )
    return {"rows": rows, "paths": paths}
