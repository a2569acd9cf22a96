"""One checkpoint on the learned detector's proposals and on the oracle's (ours; issue 41): the two `smv2d eval`
folders of the same checkpoint, one as trained (learned proposals) and one with ``--set model.detector=oracle``
(projected GT boxes, the diagnostic upper bound), side by side with their ratio: mAP and NDS as the devkit prints
them (fractions), the proposals' 2D recall and AP50 (boxes >= 16 px), the matching top-1 and the stereo / mono depth
error on correct-history RoIs (a proposal that is not a GT box is matched through its IoU-assigned GT box).

    python scripts/proposals_report.py --learned work_dirs/synth-cpu-stereo/eval_synth_val \\
        --oracle work_dirs/synth-cpu-stereo/eval_synth_val_oracle --out learned_vs_oracle
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smv2d.engine.checkpoint import git_commit  # noqa: E402
from smv2d.report.script_report import write_script_report  # noqa: E402


def read(folder: Path) -> dict:
    path = folder / "metrics_summary.json"
    if not path.is_file():
        raise SystemExit(f"{path}: no such file (run `smv2d eval` into {folder} first)")
    return json.loads(path.read_text())


def provenance_of(folder: Path) -> dict:
    """The provenance columns `smv2d eval` wrote into metrics.csv (dataset, preset, detector, checkpoint, commits)."""
    path = folder / "metrics.csv"
    return pd.read_csv(path).iloc[0].to_dict() if path.is_file() else {}


def figures(summary: dict) -> dict[str, float | None]:
    diag = summary.get("diagnostics", {})
    two_d = summary.get("detection_2d", {}).get("proposals", {})
    correct = next((r for r in diag.get("depth_errors_m", []) if r["subset"] == "correct history"), None)
    ratio = None
    if correct and correct.get("median mono"):
        ratio = correct["median stereo"] / correct["median mono"]
    return {
        "mAP": summary["mean_ap"],
        "NDS": summary["nd_score"],
        "proposal recall (IoU 0.5, class-agnostic, >= 16 px)": two_d.get("class-agnostic", {})
        .get(">=16", {})
        .get("recall50"),
        "proposal AP50 (class-aware, >= 16 px)": two_d.get("class-aware", {}).get(">=16", {}).get("AP50"),
        "proposals per view": diag.get("proposals", {}).get("per_view_mean"),
        "matching top-1": diag.get("matching_top1_accuracy"),
        "stereo / mono median depth error (correct history)": ratio,
    }


def table(learned: dict, oracle: dict, also: dict[str, dict] | None = None) -> pd.DataFrame:
    """The rows; ``also``: further evaluations of the same checkpoint on learned proposals (label -> summary), whose
    mAP / NDS and ratio to the oracle's are added."""
    a, b = figures(learned), figures(oracle)
    rows = []
    for key in a:
        rows.append({"metric": f"{key} (learned proposals)", "value": a[key]})
        rows.append({"metric": f"{key} (oracle proposals)", "value": b[key]})
        if key in ("mAP", "NDS"):
            rows.append({"metric": f"learned / oracle {key}", "value": a[key] / b[key] if b[key] else None})
            for label, summary in (also or {}).items():
                value = figures(summary)[key]
                rows.append({"metric": f"{key} (learned proposals, {label})", "value": value})
                rows.append(
                    {"metric": f"learned / oracle {key} ({label})", "value": value / b[key] if b[key] else None}
                )
    return pd.DataFrame(rows).round(4)


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--learned", type=Path, required=True, help="eval folder of the checkpoint as trained")
    ap.add_argument("--oracle", type=Path, required=True, help="eval folder with --set model.detector=oracle")
    ap.add_argument(
        "--also",
        action="append",
        default=[],
        metavar="LABEL=DIR",
        help="another eval folder of the same checkpoint on learned proposals (e.g. another box score), repeatable",
    )
    ap.add_argument("--out", default="learned_vs_oracle")
    ap.add_argument("--report-dir", type=Path, default=Path("reports"))
    args = ap.parse_args(argv)
    learned, oracle = read(args.learned), read(args.oracle)
    also = {}
    for item in args.also:
        label, sep, folder = item.partition("=")
        if not sep:
            raise SystemExit(f"--also {item!r}: expected LABEL=DIR")
        also[label] = read(Path(folder))
    prov = [provenance_of(d) for d in (args.learned, args.oracle)]
    if prov[0].get("checkpoint") != prov[1].get("checkpoint"):
        raise SystemExit(f"{args.learned} and {args.oracle} evaluate different checkpoints: {prov[0]} / {prov[1]}")
    provenance = (
        f"Dataset {prov[0].get('dataset')}, split {prov[0].get('split')}; checkpoint {prov[0].get('checkpoint')} "
        f"(preset {prov[0].get('preset')}, trained at {prov[0].get('trained_at_commit')}), evaluated at "
        f"{prov[0].get('commit')} with detector {prov[0].get('detector')} ({args.learned}) and with "
        f"{prov[1].get('detector')} ({args.oracle})"
    )
    write_script_report(
        args.out,
        "One checkpoint on learned and on oracle proposals",
        "mAP / NDS as fractions (the devkit's); the oracle proposals are the projected GT boxes of the evaluable "
        "objects (5 % jitter, 5 % dropped, score 1): the diagnostic upper bound of the 3D stage on these weights.",
        provenance,
        table(learned, oracle, also),
        "proposals_report.py",
        argv,
        commit=git_commit(),
        report_dir=args.report_dir,
    )
    print((args.report_dir / f"{args.out}.md").read_text())


if __name__ == "__main__":
    main(sys.argv[1:])
