"""What a gate could make of the stereo and mono depths with more inputs (ours; docs/experiments/isolated-branch.md,
"What a better gate could be worth").

`smv2d eval` writes one diagnostics row per RoI matched to a GT box, with the mono prior's depth, the sweep's depth
and what the gate read. Here a boosted-tree classifier (scikit-learn's HistGradientBoostingClassifier; scikit-learn
comes with nuscenes-devkit) learns "the stereo depth is closer to GT than the mono prior" from one input set, on
the even samples and tested on the odd ones and the other way round, and fuses the two depths as eq. 16 does,
c d_stereo + (1 - c) d_mono, with its probability as c. The median |depth - GT| of that fusion, against the run's
own fused reference, says how much an input set could be worth to the gate (an upper bound of sorts: the selector
is fit on the validation split's own distribution, the model's gate on the training split's during training).
Input sets: `gate` what the gate of the CPU preset reads (as the diagnostics carry it: moving probability,
stereo / mono log-disagreement, the window's log-width, the dummy mass), `+ camera`, `+ range` (the mono range),
`+ parallax` (RTSM's sweep parallax), `context` (camera, range and parallax: what the retired `model.gate_context`
added, with the camera's azimuth in place of its index).

    python scripts/gate_selector_bound.py --runs work_dirs/iso-mixed-0,work_dirs/iso-mixed-1 --out gate_selector_bound
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from smv2d.engine.checkpoint import git_commit
from smv2d.report.script_report import load_diagnostics, write_script_report

GATE = ["moving_prob", "disagreement", "window_log_width", "dummy_mass"]
INPUT_SETS = {
    "gate": GATE,
    "+ camera": GATE + ["camera"],
    "+ range": GATE + ["log_range"],
    "+ parallax": GATE + ["log_parallax"],
    "context": GATE + ["camera", "log_range", "log_parallax"],
}


def load(run: Path, split: str) -> pd.DataFrame:
    df = load_diagnostics(run, split)
    missing = [
        c for c in ("depth_stereo", "depth_fused", "window_lo", "dummy_mass", "moving_prob", "parallax") if c not in df
    ]
    if missing:
        raise SystemExit(
            f"{run / f'eval_{split}' / 'diagnostics.csv'}: no column {', '.join(missing)} (a mixed-query run with the moving head, evaluated "
            "at a commit whose diagnostics carry the sweep's parallax, is needed)"
        )
    return df


def features(df: pd.DataFrame) -> pd.DataFrame:
    """The RoIs with a memory (a sweep ran), with the derived inputs."""
    e = df[df["depth_stereo"].notna()].copy()
    e["disagreement"] = np.log(e["depth_stereo"] / e["depth_mono"])
    e["window_log_width"] = np.log(e["window_hi"] / e["window_lo"])
    e["log_range"] = np.log(e["depth_mono"].clip(lower=1.0))
    e["log_parallax"] = np.log1p(e["parallax"])
    return e


def selector_errors(e: pd.DataFrame, inputs: list[str], seed: int = 0) -> np.ndarray:
    """|c d_stereo + (1 - c) d_mono - GT| per RoI, c from a selector fit on the other parity of samples."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    x, y = (
        e[inputs].fillna(0.0).to_numpy(float),
        ((e["depth_stereo"] - e["gt_depth"]).abs() < (e["depth_mono"] - e["gt_depth"]).abs()).to_numpy(),
    )
    even = (e["sample"] % 2 == 0).to_numpy()
    c = np.zeros(len(e))
    for train, test in [(even, ~even), (~even, even)]:
        if len(np.unique(y[train])) < 2:  # one class only: its rate
            c[test] = float(y[train].mean()) if train.any() else 0.5
            continue
        clf = HistGradientBoostingClassifier(max_iter=200, learning_rate=0.05, max_depth=4, random_state=seed)
        c[test] = clf.fit(x[train], y[train]).predict_proba(x[test])[:, 1]
    fused = c * e["depth_stereo"].to_numpy() + (1 - c) * e["depth_mono"].to_numpy()
    return np.abs(fused - e["gt_depth"].to_numpy())


def table(runs: dict[str, pd.DataFrame]) -> pd.DataFrame:
    records = []
    for name, df in runs.items():
        e = features(df)
        history = e["history"].fillna(False).to_numpy(bool)
        own = (e["depth_fused"] - e["gt_depth"]).abs().to_numpy()
        rows = [
            ("the run's own fused reference", own),
            ("mono prior", (e["depth_mono"] - e["gt_depth"]).abs().to_numpy()),
            ("stereo depth", (e["depth_stereo"] - e["gt_depth"]).abs().to_numpy()),
            *[(f"selector: {k}", selector_errors(e, v)) for k, v in INPUT_SETS.items()],
        ]
        for label, err in rows:
            records.append(
                {
                    "run": name,
                    "fusion": label,
                    "RoIs": len(e),
                    "median all": np.median(err),
                    "median history": np.median(err[history]) if history.any() else np.nan,
                    "median no history": np.median(err[~history]) if (~history).any() else np.nan,
                }
            )
    per_run = pd.DataFrame(records)
    mean = per_run.groupby("fusion", sort=False)[["median all", "median history", "median no history"]].mean()
    mean = mean.reset_index().assign(run="mean over runs", RoIs=np.nan)
    return pd.concat([per_run, mean[per_run.columns]], ignore_index=True).round(3)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", required=True, help="DIR[,DIR...]: mixed-query runs with the moving head")
    parser.add_argument("--split", default="synth_val")
    parser.add_argument("--out", default="gate_selector_bound", help="reports/<out>.md / .csv")
    args = parser.parse_args(argv)
    dirs = [Path(d) for d in args.runs.split(",") if d.strip()]
    result = table({str(d): load(d, args.split) for d in dirs})
    text = write_script_report(
        args.out,
        "What the gate could make of more inputs: an offline selector on the diagnostics (ours)",
        "Not a table of the paper. Median |camera depth - GT| (m) of the depth fused as eq. 16 does, over the RoIs "
        "matched to a GT box that have a memory (a sweep ran), on all of them and split by the run's own history "
        "flag (no history: the RoIs the moving head called moving and those without a valid prior, whose "
        'reference is the mono prior). `selector: X`: c from a boosted-tree classifier of "stereo closer than '
        "mono\" on the inputs X, fit on the other half of the split's samples (see the script's docstring).",
        f"Dataset: synth, split {args.split}; runs: {', '.join(map(str, dirs))}",
        result,
        "gate_selector_bound.py",
        argv if argv is not None else sys.argv[1:],
        commit=git_commit(),
    )
    print(text)


if __name__ == "__main__":
    main()
