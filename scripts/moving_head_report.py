"""The static-world sweep on moving objects (ours): one row per `smv2d eval` output folder, the numbers issue 12's
point 5 asks for (stereo / mono median depth error on correct-history RoIs, static and moving) beside the moving
head's diagnostics and the branch's error on every right match (the mono prior where the branch declined the sweep),
from metrics.csv (mAP, NDS, commits) and metrics_summary.json (diagnostics). Writes reports/NAME.md / .csv.

    python scripts/moving_head_report.py --out moving_head \\
        --row "make demo (synth-cpu)=work_dirs/synth-cpu/eval_synth_val" \\
        --row "+ moving head, static only=work_dirs/synth-cpu-moving/eval_synth_val"
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from datetime import datetime, timezone
from pathlib import Path

import pandas as pd

from smv2d.engine.checkpoint import git_commit
from smv2d.report.metrics import _markdown


def row(label: str, folder: Path) -> dict:
    metrics = pd.read_csv(folder / "metrics.csv").iloc[0]
    diag = json.loads((folder / "metrics_summary.json").read_text()).get("diagnostics", {})
    table = {r["subset"]: r for r in diag.get("depth_errors_m", [])}
    out = {"run": label, "mAP": 100 * metrics["mAP"], "NDS": 100 * metrics["NDS"]}

    def ratio(subset: str) -> float | None:
        r = table.get(subset) or {}
        return (
            r["median stereo"] / r["median mono"]
            if r.get("median stereo") is not None and r.get("median mono")
            else None
        )

    out.update(
        {
            "correct-history RoIs": (table.get("correct history") or {}).get("RoIs"),
            "stereo / mono, correct history": ratio("correct history"),
            "static": ratio("correct history, static"),
            "moving": ratio("correct history, moving"),
            "static stereo (m)": (table.get("correct history, static") or {}).get("median stereo"),
        }
    )
    branch, head = diag.get("branch") or {}, diag.get("moving_head") or {}
    out.update(
        {
            "right matches with history": branch.get("correct_match_history_rate"),
            "branch / mono, right matches": branch.get("branch_to_mono_correct_match"),
            "head AUC": head.get("auc_moving"),
            "head recall": head.get("recall_moving"),
            "head false-moving rate": head.get("false_moving_rate_static"),
            "trained at": metrics.get("trained_at_commit"),
            "evaluated at": metrics.get("commit"),
        }
    )
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--row", action="append", required=True, help="LABEL=EVAL_DIR (repeatable, in table order)")
    p.add_argument("--out", default="moving_head", help="report name under --report-dir")
    p.add_argument("--report-dir", type=Path, default=Path("reports"))
    p.add_argument("--title", default="The static-world sweep on moving objects: a moving head (ours)")
    args = p.parse_args(argv)
    rows = []
    for value in args.row:
        label, sep, folder = value.partition("=")
        if not sep or not Path(folder).is_dir():
            raise SystemExit(f"--row {value!r}: expected LABEL=EVAL_DIR with an existing folder (smv2d eval's --out)")
        for name in ("metrics.csv", "metrics_summary.json"):
            if not (Path(folder) / name).is_file():
                raise SystemExit(f"--row {value!r}: {Path(folder) / name} is missing (not an smv2d eval folder)")
        rows.append(row(label, Path(folder)))
    df = pd.DataFrame(rows)
    args.report_dir.mkdir(parents=True, exist_ok=True)
    df.to_csv(args.report_dir / f"{args.out}.csv", index=False)
    shown = df.copy()
    for c in shown.columns:
        if shown[c].dtype.kind == "f":
            shown[c] = shown[c].map(
                lambda v, c=c: "-" if pd.isna(v) else f"{v:.2f}" if c in ("mAP", "NDS") else f"{v:.3f}"
            )
    command = "python scripts/moving_head_report.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    lines = [
        f"# {args.title}",
        "",
        f"Dataset: the embedded synthetic world (nuScenes format), split synth_val (180 samples); profile: the "
        f"`synth-cpu` schedule (1260 iterations), oracle 2D detector, CPU, seed 0 (one seed per row: the seed std "
        f"of this preset's mAP is about 2 points, README). Report built at {git_commit()} on "
        f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC by `{command}`.",
        "",
        "Ratios are median depth errors (camera depth of the object centre) over the mono prior's on the same "
        'RoIs. "Correct history": the object was among the previous RoIs, its top-1 match is right and the '
        'branch gave it history (RoIs the moving head declines are left out). "Branch, right matches": every '
        "RoI whose top-1 match is right, with the stereo depth where it has history and the mono prior where "
        "the branch fell back (eq. 20). Issue 12's target: stereo / mono <= 0.7 on correct-history RoIs.",
        "",
        _markdown(shown),
        "",
    ]
    (args.report_dir / f"{args.out}.md").write_text("\n".join(lines))
    print(f"{args.report_dir / args.out}.md / .csv: {len(df)} rows")


if __name__ == "__main__":
    main()
