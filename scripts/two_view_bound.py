"""Where two frames without velocities cap temporal stereo (ours; docs/experiments/two-view-bound.md).

For the RoIs with a correct history (their top-1 match is their own previous RoI) of finished runs' diagnostics
(``smv2d eval``'s diagnostics.csv), the depth an ideal static-world sweep would pick (exact GT centres in both
frames, every depth tried; smv2d/engine/two_view.py), beside the run's own mono and stereo depths; and what the
stereo / mono target of issue 12 (median stereo error <= 0.7x the mono prior's, correct history) would read if the
moving objects' stereo depth were only as good as their mono depth, or as good as the ideal sweep. Default runs:
Table IV's three mixed-query seeds (reports/query.csv's keys in work_dirs/ablate/synthetic/).
Writes reports/two_view_bound.md / .csv and reports/figures/two_view_bound.png.

    python scripts/two_view_bound.py [--runs "seed 0=work_dirs/ablate/synthetic/7607be228908" ...]
"""

from __future__ import annotations

import argparse
import shlex
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd

ALONG = 0.9
"""|cos| of the angle between an object's motion and the ego's displacement above which it moves along the
temporal baseline (where its own motion reads as a depth change)."""


def default_runs(
    csv: Path = Path("reports/query.csv"), root: Path = Path("work_dirs/ablate/synthetic")
) -> dict[str, Path]:
    table = pd.read_csv(csv)
    mixed = table[table["row"] == "mixed"]
    return {f"Table IV mixed, seed {int(r.seed)} ({r.key})": root / r.key for r in mixed.itertuples()}


def _median(values: pd.Series) -> float:
    from smv2d.engine.diagnostics import _stat

    median = _stat(values, "median")
    return float("nan") if median is None else median


def eval_dir(run: Path) -> Path | None:
    """The run's evaluation: ``eval/`` (ablation rows) or ``eval_<split>/`` (``smv2d eval``'s default)."""
    found = [d for d in [run / "eval", *sorted(run.glob("eval_*"))] if (d / "diagnostics.csv").is_file()]
    return found[0] if found else None


def run_row(label: str, run: Path) -> tuple[dict, pd.DataFrame]:
    from smv2d.config.io import load
    from smv2d.data.factory import build_dataset
    from smv2d.engine.two_view import add_two_view_depth

    cfg = load(run / "config.toml")
    evaluation = eval_dir(run)
    diagnostics = pd.read_csv(evaluation / "diagnostics.csv")
    rois = add_two_view_depth(diagnostics, build_dataset(cfg.data, cfg.data.val_split, progress=False))
    rois = rois[rois["correct_match"].astype(str) == "True"].dropna(subset=["depth_two_view"])
    err = {k: (rois[f"depth_{k}"] - rois["gt_depth"]).abs() for k in ("mono", "stereo", "two_view")}
    moving = rois["moving"].astype(str) == "True"
    along = moving & (rois["motion_along_baseline"] > ALONG)
    crossing = moving & (rois["motion_along_baseline"] <= ALONG)
    mono = _median(err["mono"])
    row = {
        "run": label,
        "RoIs (correct history)": len(rois),
        "moving share": round(float(moving.mean()), 3),
        "moving along the baseline": int(along.sum()),
        "moving across it": int(crossing.sum()),
    }
    for name, subset in (("static", ~moving), ("moving", moving), ("moving along", along), ("moving across", crossing)):
        for source in ("mono", "stereo", "two_view"):
            row[f"median {source} {name} (m)"] = round(_median(err[source][subset]), 3)
    row["stereo / mono (as measured)"] = round(_median(err["stereo"]) / mono, 3)
    row["stereo / mono, moving at their mono depth"] = round(
        _median(err["stereo"].where(~moving, err["mono"])) / mono, 3
    )
    row["stereo / mono, moving at the ideal sweep"] = round(
        _median(err["stereo"].where(~moving, err["two_view"])) / mono, 3
    )
    row["ideal sweep / mono (static exact)"] = round(_median(err["two_view"]) / mono, 3)
    row["moving: ideal sweep worse than mono"] = round(float((err["two_view"][moving] > err["mono"][moving]).mean()), 3)
    row["moving: rank corr. stereo vs ideal-sweep error"] = round(
        float(err["stereo"][moving].rank().corr(err["two_view"][moving].rank())), 3
    )
    # static objects: how closely the sweep's depth follows the GT inside the window (log-position in [0, 1])
    static = rois[~moving]
    lo, hi = np.log(static["window_lo"]), np.log(static["window_hi"])
    gt_at, stereo_at = (np.log(static["gt_depth"]) - lo) / (hi - lo), (np.log(static["depth_stereo"]) - lo) / (hi - lo)
    inside = (gt_at >= 0) & (gt_at <= 1)
    slope = np.polyfit(gt_at[inside], stereo_at[inside], 1)[0] if inside.sum() > 2 else float("nan")
    row["static: GT inside the window"] = round(float(inside.mean()), 3)
    row["static, GT inside: median stereo error (m)"] = round(_median(err["stereo"][~moving][inside]), 3)
    row["static, GT inside: slope of stereo on GT position"] = round(float(slope), 3)
    row["static, GT inside: corr. stereo / GT position"] = round(
        float(np.corrcoef(gt_at[inside], stereo_at[inside])[0, 1]), 3
    )
    metrics = pd.read_csv(evaluation / "metrics.csv").iloc[0]
    row.update({k: metrics.get(k, "") for k in ("dataset", "split", "preset", "detector", "trained_at_commit")})
    rois = rois.assign(run=label, err_mono=err["mono"], err_stereo=err["stereo"], err_two_view=err["two_view"])
    return row, rois


def plot(rois: pd.DataFrame, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from smv2d.report.ablation import save_figure

    moving = rois[rois["moving"].astype(str) == "True"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(9.6, 3.9))
    floor = 0.02
    for subset, colour, name in (
        (moving[moving["motion_along_baseline"] > ALONG], "tab:red", "along the baseline"),
        (moving[moving["motion_along_baseline"] <= ALONG], "tab:green", "across it"),
    ):
        left.scatter(
            subset["err_two_view"].clip(lower=floor),
            subset["err_stereo"].clip(lower=floor),
            s=5,
            alpha=0.5,
            color=colour,
            label=f"moving, {name} ({len(subset)})",
        )
    left.axhline(moving["err_mono"].median(), color="k", ls="--", lw=0.8, label="median mono error, moving")
    left.plot([floor, 200], [floor, 200], color="grey", lw=0.6)
    left.set(
        xscale="log",
        yscale="log",
        xlabel="ideal static-world sweep: |depth - GT| (m)",
        ylabel="the network's stereo: |depth - GT| (m)",
        title="moving objects, correct history, the runs pooled",
    )
    left.legend(fontsize=6)
    bins = np.geomspace(floor, 200, 40)
    for column, colour, name in (
        ("err_mono", "tab:blue", "mono prior"),
        ("err_stereo", "tab:orange", "stereo (network)"),
        ("err_two_view", "tab:red", "ideal static-world sweep"),
    ):
        right.hist(moving[column].clip(lower=floor), bins=bins, histtype="step", color=colour, label=name)
    right.set(xscale="log", xlabel="|depth - GT| (m), moving objects, correct history", ylabel="RoIs (the runs pooled)")
    right.legend(fontsize=6)
    return save_figure(fig, path, title)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--runs", action="append", default=[], help="LABEL=RUN_DIR (repeatable); default: Table IV's mixed seeds"
    )
    parser.add_argument("--report-dir", type=Path, default=Path("reports"))
    args = parser.parse_args(argv)
    runs = dict(r.rsplit("=", 1) for r in args.runs) if args.runs else default_runs()  # a label may hold "="
    for run in runs.values():
        if eval_dir(Path(run)) is None:
            print(
                f"{run}: no eval/ or eval_<split>/ with a diagnostics.csv (run `smv2d eval` on it first)",
                file=sys.stderr,
            )
            return 2
    rows, frames = zip(*(run_row(label, Path(run)) for label, run in runs.items()))
    table = pd.DataFrame(rows)
    from smv2d.engine.checkpoint import git_commit
    from smv2d.report.metrics import _markdown
    from smv2d.utils.io import atomic_write_text

    out = args.report_dir
    (out / "figures").mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "two_view_bound.csv", index=False)
    title = "Temporal stereo without velocities: the two-view bound (ours)"
    figure = plot(pd.concat(frames), out / "figures" / "two_view_bound.png", title)
    command = "python scripts/two_view_bound.py" + "".join(f" --runs {shlex.quote(r)}" for r in args.runs)
    prov = pd.DataFrame(
        {
            "field": [
                "dataset",
                "split",
                "preset",
                "detector",
                "runs",
                "trained_at_commit",
                "commit",
                "date",
                "command",
            ],
            "value": [
                table["dataset"].iloc[0],
                table["split"].iloc[0],
                table["preset"].iloc[0],
                table["detector"].iloc[0],
                ", ".join(str(r) for r in runs.values()),
                ", ".join(sorted(set(map(str, table["trained_at_commit"])))),
                git_commit(),
                datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                command,
            ],
        }
    )
    headline = [
        "run",
        "RoIs (correct history)",
        "moving share",
        "median mono moving (m)",
        "median stereo moving (m)",
        "median two_view moving (m)",
        "stereo / mono (as measured)",
        "stereo / mono, moving at their mono depth",
        "stereo / mono, moving at the ideal sweep",
        "moving: ideal sweep worse than mono",
        "moving: rank corr. stereo vs ideal-sweep error",
    ]
    static_columns = [
        "run",
        "median mono static (m)",
        "median stereo static (m)",
        "median two_view static (m)",
        "static: GT inside the window",
        "static, GT inside: median stereo error (m)",
        "static, GT inside: slope of stereo on GT position",
        "static, GT inside: corr. stereo / GT position",
    ]
    lines = [
        f"# {title}",
        "",
        "Not a table of the paper. For each run's RoIs with a correct history, the depth an ideal static-world "
        "temporal-stereo sweep picks: the GT centres in both frames (a perfect match and a perfect matching "
        "cost), every depth along the current ray tried (0.5-150 m), the one seen from the previous camera in "
        "the direction of the object's previous centre (`smv2d/engine/two_view.py`). It is exact for objects "
        "at rest (tested) and, for moving ones, the depth their own motion fakes: what eq. 14's ego-only warp "
        "measures, with any network. The counterfactual columns recompute the stereo / mono target of issue 12 "
        "(median stereo error over median mono error, correct history, target <= 0.7) with the moving "
        "objects' stereo error replaced by their mono error, or by the ideal sweep's.",
        "",
        "## Provenance",
        "",
        _markdown(prov),
        "",
        "## Headline",
        "",
        _markdown(table[headline]),
        "",
        "## Static objects: what limits the sweep",
        "",
        _markdown(table[static_columns]),
        "",
        f"![{title}](figures/{figure.name})",
        "",
        "## All columns",
        "",
        _markdown(table),
        "",
        f"Errors: medians of |camera depth - GT| (m). Moving: GT speed > 0.5 m/s; along the baseline: |cos| of "
        f"the angle between the object's motion and the ego's displacement > {ALONG}. Static objects whose GT "
        "depth lies inside the search window: the slope and correlation of the stereo depth's position in the "
        "window (log depth, 0 = near end, 1 = far end) against the GT's (1 and 1 for a sweep that finds the GT; "
        "0 for one that returns the window's centre).",
        "",
    ]
    atomic_write_text(out / "two_view_bound.md", "\n".join(lines))
    print(f"{out / 'two_view_bound.md'} (+ .csv, {figure})")
    print(table[headline].to_string(index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
