"""Where mixed queries gain and lose against mono queries, RoI by RoI (ours).

`smv2d eval` writes one diagnostics row per RoI matched to a GT box (eval_<split>/diagnostics.csv). With the oracle
2D detector the RoIs of one split are the same in every run (checked here: same samples, cameras, identities and GT
depths, row by row), so a mixed-query run's own history flags split them, and each subset's median |camera depth -
GT| of the final boxes is compared with the mono-query runs' on the very same RoIs. The subsets: RoIs whose
reference used the stereo branch (history) and those where it was the mono prior, each split static / moving (GT
speed > 0.5 m/s), and the new objects (not in the previous frame).

    python scripts/subset_depth.py --mono work_dirs/iso-mono-0,work_dirs/iso-mono-1 \\
        --runs "mixed=work_dirs/iso-mixed-0,work_dirs/iso-mixed-1" --out subset_depth
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from smv2d.engine.checkpoint import git_commit
from smv2d.report.script_report import load_diagnostics, write_script_report

ALIGN = ["sample", "camera", "identity", "gt_depth"]


def aligned(reference: pd.DataFrame, other: pd.DataFrame, name: str) -> None:
    if len(reference) != len(other) or not np.allclose(reference[ALIGN].to_numpy(float), other[ALIGN].to_numpy(float)):
        raise SystemExit(
            f"{name}: its RoIs are not those of the first run (a learnt 2D detector or another split?); "
            "this comparison needs the same RoIs in every run (model.detector = oracle)"
        )


def subsets(mixed: pd.DataFrame) -> dict[str, np.ndarray]:
    if "history" not in mixed:
        raise SystemExit("a --runs run has no history column: it is not a mixed- or stereo-query run")
    history = mixed["history"].fillna(False).to_numpy(bool)
    moving = mixed["moving"].to_numpy(bool)
    new = ~mixed["in_previous"].fillna(False).to_numpy(bool)
    return {
        "all": np.ones(len(mixed), bool),
        "stereo reference, static": history & ~moving,
        "stereo reference, moving": history & moving,
        "mono reference, static": ~history & ~moving,
        "mono reference, moving": ~history & moving,
        "new objects": new,
    }


def error(df: pd.DataFrame, estimate: str) -> np.ndarray:
    return (df[f"depth_{estimate}"] - df["gt_depth"]).abs().to_numpy()


def median(values: np.ndarray, axis: int | None = None):
    """np.median, NaN (without numpy's warning) for an empty subset."""
    if values.shape[-1] == 0:
        return np.full(values.shape[0], np.nan) if axis == 1 else np.nan
    return np.median(values, axis=axis)


def table(mono_runs: list[pd.DataFrame], groups: dict[str, list[pd.DataFrame]]) -> pd.DataFrame:
    mono_final = np.stack([error(d, "final") for d in mono_runs])  # (runs, RoIs)
    mono_prior = np.stack([error(d, "mono") for d in mono_runs])
    records = []
    for label, runs in groups.items():
        for name in subsets(runs[0]):
            per_run = []
            for run in runs:
                mask = subsets(run)[name]
                per_run.append(
                    {
                        "RoIs": mask.sum(),
                        "final": median(error(run, "final")[mask]),
                        "mono final": median(mono_final[:, mask], axis=1).mean(),
                        "prior": median(error(run, "mono")[mask]),
                        "mono prior": median(mono_prior[:, mask], axis=1).mean(),
                    }
                )
            mean = pd.DataFrame(per_run).mean()
            records.append(
                {
                    "group": label,
                    "subset": name,
                    "RoIs (mean over runs)": round(mean["RoIs"]),
                    "median final (group)": round(mean["final"], 3),
                    "median final, mono queries": round(mean["mono final"], 3),
                    "median mono prior (group)": round(mean["prior"], 3),
                    "median mono prior, mono queries": round(mean["mono prior"], 3),
                }
            )
    return pd.DataFrame(records)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mono", required=True, help="DIR[,DIR...]: the mono-query runs")
    parser.add_argument("--runs", action="append", required=True, help="LABEL=DIR[,DIR...]: mixed-query runs")
    parser.add_argument("--split", default="synth_val")
    parser.add_argument("--out", default="subset_depth", help="reports/<out>.md / .csv")
    parser.add_argument("--title", default="Final depth errors of mixed against mono queries, RoI by RoI")
    args = parser.parse_args(argv)

    mono_dirs = [Path(d) for d in args.mono.split(",") if d.strip()]
    mono_runs = [load_diagnostics(d, args.split) for d in mono_dirs]
    groups: dict[str, list[pd.DataFrame]] = {}
    names: dict[str, list[Path]] = {}
    for value in args.runs:
        label, sep, dirs = value.partition("=")
        if not sep or not dirs.strip():
            raise SystemExit(f"--runs {value!r}: expected LABEL=DIR[,DIR...]")
        names[label] = [Path(d) for d in dirs.split(",") if d.strip()]
        groups[label] = [load_diagnostics(d, args.split) for d in names[label]]
    for label, runs in [("mono", mono_runs), *groups.items()]:
        for d, run in zip(names.get(label, mono_dirs), runs):
            aligned(mono_runs[0], run, str(d))
    result = table(mono_runs, groups)
    text = write_script_report(
        args.out,
        args.title,
        "Not a table of the paper (ours). Median |camera depth - GT| (m) of the final boxes and of the mono prior "
        "on each subset of RoIs matched to a GT box; each mixed run's subsets come from its own history flags and "
        "are compared with the mono-query runs on the very same RoIs (mean of the per-run medians).",
        f"Dataset: synth, split {args.split}; mono-query runs: {', '.join(map(str, mono_dirs))}; "
        + "; ".join(f"{k}: {', '.join(map(str, v))}" for k, v in names.items()),
        result,
        "subset_depth.py",
        argv if argv is not None else sys.argv[1:],
        commit=git_commit(),
    )
    print(text)


if __name__ == "__main__":
    main()
