"""Seed noise, the validation split's own noise and the temporal-stereo targets (ours).

Each --runs group is one configuration trained with several seeds (work dirs holding latest.pth and the
eval_<split>/ that `smv2d eval` wrote). Per run: the full-split mAP / NDS, the spread of random half-split
scores (the split's noise, a lower bound; smv2d/engine/val_noise.py says how), the matching top-1 and the
stereo / mono median depth error on correct-history RoIs (the diagnostics); per group: the seeds' mean and
standard deviation (--from-csv takes a group's runs from an earlier report's per-run csv, as measured and
labelled there: runs whose work dirs are gone, e.g. on a fresh machine); each --compare A,B gives the gap A - B with issue 12's criterion (above by at least twice the
larger seed std) and issue 13's (A's seed std at most a third of the gap); several also a plot.
Writes reports/seed_noise.md / .csv.

    python scripts/seed_noise.py --compare mixed,mono --runs "mixed=work_dirs/synth-cpu,work_dirs/synth-cpu-s1,work_dirs/synth-cpu-s2" \\
        --runs "mono=work_dirs/synth-cpu-mono-s0,work_dirs/synth-cpu-mono-s1,work_dirs/synth-cpu-mono-s2"
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import sys
from datetime import datetime, timezone
from pathlib import Path


def parse_groups(values: list[str]) -> dict[str, list[Path]]:
    groups: dict[str, list[Path]] = {}
    for value in values:
        label, sep, dirs = value.partition("=")
        if not sep or not dirs.strip():
            raise SystemExit(f"--runs {value!r}: expected LABEL=DIR[,DIR...]")
        groups[label.strip()] = [Path(d.strip()) for d in dirs.split(",") if d.strip()]
    return groups


def rows_from_csv(label: str, path: Path) -> list[dict]:
    """Group `label`'s per-run rows of an earlier seed_noise csv, each run marked with the file it came from."""
    import pandas as pd

    if not path.is_file():
        raise SystemExit(
            f"--from-csv {label}={path}: no such file (a seed_noise report's csv, e.g. reports/seed_noise.csv)"
        )
    earlier = pd.read_csv(path)
    missing = {"group", "run", "seed", "mAP", "NDS"} - set(earlier.columns)
    if missing:
        raise SystemExit(f"--from-csv {label}={path}: not a seed_noise csv (no column {', '.join(sorted(missing))})")
    picked = earlier[earlier["group"] == label]
    if picked.empty:
        raise SystemExit(
            f"--from-csv {label}={path}: no rows of group {label!r} (it has "
            f"{', '.join(map(str, earlier['group'].unique()))})"
        )
    return [{**row, "run": f"{row['run']} (from {path})"} for row in picked.to_dict("records")]


def plot_pairs(summary, compares: list[list[str]], path: Path, title: str) -> None:
    """Each compared pair at its own x position: both groups' mean mAP (percent) with their seed std as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from smv2d.report.ablation import save_figure

    by = summary.set_index("group")
    fig, ax = plt.subplots(figsize=(max(6.4, 1.5 * len(compares)), 4.0))  # room for each pair's two-line label
    for side, colour in ((0, "tab:blue"), (1, "tab:orange")):
        means = [100 * by.loc[pair[side], "mean mAP"] for pair in compares]
        stds = [100 * (by.loc[pair[side], "seed std mAP"] or 0.0) for pair in compares]
        ax.errorbar(
            [i + (side - 0.5) * 0.1 for i in range(len(compares))],
            means,
            yerr=stds,
            fmt="o",
            capsize=4,
            color=colour,
            label="B (second)" if side else "A (first of each pair)",
        )
    ax.set_xticks(range(len(compares)), [f"{a}\nvs {b}" for a, b in compares], fontsize=8)
    ax.set_ylabel("mAP (%), mean +- seed std")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, title)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", action="append", required=True, help="LABEL=DIR,DIR,... (repeatable)")
    parser.add_argument(
        "--from-csv",
        action="append",
        default=[],
        help="LABEL=CSV (repeatable): group LABEL's rows of an earlier seed_noise report's csv, "
        "with the commits and numbers measured there",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=50,
        help="random halves per run (0: no split noise, the full-split scores from metrics.csv)",
    )
    parser.add_argument(
        "--eval-dir", default=None, help="the folder of each run holding smv2d eval's files (default eval_<val split>)"
    )
    parser.add_argument("--out", default="seed_noise", help="report name under --report-dir (NAME.md / NAME.csv)")
    parser.add_argument("--title", default="Seed noise against the validation split's noise (ours)")
    parser.add_argument(
        "--compare",
        action="append",
        default=[],
        help="A,B (repeatable): group A's mean mAP against B's, with the two noise criteria (issue 12: "
        "above by >= 2x the larger seed std; issue 13: A's seed std <= a third of the gap); "
        "with several, also a plot of the pairs (figures/NAME.png)",
    )
    parser.add_argument("--report-dir", type=Path, default=Path("reports"))
    args = parser.parse_args(argv)
    groups = parse_groups(args.runs)
    previous = {label: paths[0] for label, paths in parse_groups(args.from_csv).items()}
    for label in set(previous) & set(groups):
        raise SystemExit(f"group {label!r} given both by --runs and --from-csv: name one source")
    compares = [[c.strip() for c in value.split(",")] for value in args.compare]
    for value, pair in zip(args.compare, compares):
        if len(pair) != 2 or not set(pair) <= set(groups) | set(previous):
            raise SystemExit(f"--compare {value!r}: give two of the groups {', '.join([*groups, *previous])}, e.g. A,B")
    for d in (d for ds in groups.values() for d in ds):
        if not (d / "latest.pth").is_file():
            print(f"{d}: no latest.pth (train it first: smv2d train ... --work-dir {d})", file=sys.stderr)
            return 2

    import json

    import pandas as pd

    from smv2d.ablation.variants import stereo_mono_ratios
    from smv2d.config import from_dict
    from smv2d.data.factory import build_dataset
    from smv2d.engine.checkpoint import git_commit, load_checkpoint
    from smv2d.engine.val_noise import split_half_noise
    from smv2d.report.metrics import _markdown
    from smv2d.utils.io import atomic_write_text

    rows, sources = [], {}
    for label, dirs in groups.items():
        for d in dirs:
            ckpt = load_checkpoint(d / "latest.pth")
            cfg = from_dict(ckpt["config"])
            split = cfg.data.val_split
            results = d / (args.eval_dir or f"eval_{split}") / "results_nusc.json"
            if not results.is_file():
                print(f"{results}: missing; run smv2d eval -c {d / 'latest.pth'} first", file=sys.stderr)
                return 2
            key = (cfg.data.dataset, cfg.data.dataroot, split)
            if key not in sources:
                sources[key] = build_dataset(cfg.data, split, progress=False)
            source = sources[key]
            scored = pd.read_csv(results.parent / "metrics.csv").iloc[0]  # smv2d eval's full-split scores
            if args.rounds:
                noise = split_half_noise(results, source.nusc, source.split, rounds=args.rounds)
            else:
                noise = {
                    "samples": int(scored["samples"]),
                    "rounds": 0,
                    "mAP": float(scored["mAP"]),
                    "NDS": float(scored["NDS"]),
                    "split std mAP": float("nan"),
                    "split std NDS": float("nan"),
                }
            diag = json.loads((results.parent / "metrics_summary.json").read_text()).get("diagnostics", {})
            ratios = stereo_mono_ratios(
                diag,
                {"all": "correct history", "static": "correct history, static", "moving": "correct history, moving"},
            )
            rows.append(
                {
                    "group": label,
                    "run": str(d),
                    "seed": cfg.train.seed,
                    "iterations": int(ckpt.get("iteration", 0)),
                    "trained_at_commit": ckpt.get("commit", "unknown"),
                    "image stage": (
                        f"frozen, from {cfg.model.pretrained}"
                        if cfg.model.freeze_image_stage
                        else "trained" + (f", from {cfg.model.pretrained}" if cfg.model.pretrained else "")
                    ),
                    **noise,
                    "matching top-1": diag.get("matching_top1_accuracy"),
                    **ratios,
                    # every right match (top-1 on its own object), the mono prior where the branch declined the sweep
                    "branch / mono right match": (diag.get("branch") or {}).get("branch_to_mono_correct_match"),
                    **{k: v for k, v in scored.items() if k.startswith("AP/")},
                }
            )
    for label, path in previous.items():
        rows += rows_from_csv(label, path)
    frame = pd.DataFrame(rows)
    ap_columns = [c for c in frame.columns if c.startswith("AP/")]
    per_class = pd.DataFrame(
        [
            {
                "group": label,
                "mean mAP": round(g["mAP"].mean(), 4),
                "seed std mAP": round(g["mAP"].std(), 4) if len(g) > 1 else None,
                **{
                    f"{c[3:]} (mean +- std)": f"{g[c].mean():.3f} +- {g[c].std():.3f}"
                    if len(g) > 1
                    else f"{g[c].mean():.3f}"
                    for c in ap_columns
                },
            }
            for label, g in frame.groupby("group", sort=False)
        ]
    )
    summary = []
    for label, g in frame.groupby("group", sort=False):
        summary.append(
            {
                "group": label,
                "seeds": ", ".join(map(str, g["seed"])),
                "mean mAP": round(g["mAP"].mean(), 4),
                "seed std mAP": round(statistics.stdev(g["mAP"]), 4) if len(g) > 1 else None,
                "split std mAP (mean over runs)": round(g["split std mAP"].mean(), 4),
                "mean NDS": round(g["NDS"].mean(), 4),
                "seed std NDS": round(statistics.stdev(g["NDS"]), 4) if len(g) > 1 else None,
                "split std NDS (mean over runs)": round(g["split std NDS"].mean(), 4),
                **{
                    f"{c} (mean)": round(pd.to_numeric(g[c], errors="coerce").mean(), 3)
                    for c in ("matching top-1", "stereo / mono all", "branch / mono right match")
                    if c in g and pd.to_numeric(g[c], errors="coerce").notna().any()
                },
            }
        )
    summary_frame = pd.DataFrame(summary)
    verdict, pairs = [], []
    for a_name, b_name in compares:
        a, b = (summary_frame.set_index("group").loc[g] for g in (a_name, b_name))
        noise = max((float(x) for x in (a["seed std mAP"], b["seed std mAP"]) if pd.notna(x)), default=0.0)
        gap = a["mean mAP"] - b["mean mAP"]
        met_12 = noise > 0 and gap >= 2 * noise
        met_13 = pd.notna(a["seed std mAP"]) and gap > 0 and float(a["seed std mAP"]) <= gap / 3
        pairs.append(
            {
                "A - B": f"{a_name} - {b_name}",
                "gap mAP": round(gap, 4),
                "seed std mAP A": a["seed std mAP"],
                "seed std mAP B": b["seed std mAP"],
                "twice the larger std": round(2 * noise, 4),
                "issue 12 (gap >= 2 x larger std)": "met" if met_12 else "not met",
                "a third of the gap": round(gap / 3, 4),
                "issue 13 (std A <= gap / 3)": "met" if met_13 else "not met",
            }
        )
    if pairs:
        verdict = [
            "## Comparisons",
            "",
            "Issue 12's target: A above B by at least twice the larger seed std; issue "
            "13's: A's seed std at most a third of the gap A - B (A: the paper's default row).",
            "",
            _markdown(pd.DataFrame(pairs)),
            "",
        ]
        if len(pairs) > 1:
            figure = args.report_dir / "figures" / f"{args.out}.png"
            plot_pairs(summary_frame, compares, figure, args.title)
            verdict += [f"![{args.out}](figures/{figure.name})", ""]
    out = args.report_dir / f"{args.out}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(out.with_suffix(".csv"), index=False)
    (dataset, root, split) = next(iter(sources))
    lines = [
        f"# {args.title}",
        "",
        "Not a table of the paper: each group is one configuration trained with several seeds on the same "
        "schedule; `stereo / mono` is the ratio of the median camera-depth errors of the stereo depth and the "
        "mono prior on correct-history RoIs (`smv2d eval`'s diagnostics); `branch / mono right match` the same ratio "
        "on every RoI whose top-1 match is its own object, counting the mono prior where the branch declined the sweep.",
        "",
        *(
            [
                "Per run, `split std` is the standard deviation of the devkit's scores on random halves of the split's "
                f"samples ({args.rounds} halves, seeded): for a per-sample average it equals the sampling spread of the "
                "full-split score; frames of a scene share their objects, so it is a lower bound. `seed std` is the "
                "standard deviation over the group's seeds (training and split noise together). Scores are fractions "
                "(the devkit's), not percent.",
                "",
            ]
            if args.rounds
            else [
                "`split std` not computed (`--rounds 0`: the full-split scores of each run's metrics.csv). `seed std` is "
                "the standard deviation over the group's seeds. Scores are fractions (the devkit's), not percent.",
                "",
            ]
        ),
        "## Provenance",
        "",
        _markdown(
            pd.DataFrame(
                {
                    "field": ["dataset", "split", "samples", "commit", "date", "command"],
                    "value": [
                        f"{dataset} ({sources[(dataset, root, split)].dataroot})",
                        split,
                        int(frame["samples"].iloc[0]),
                        git_commit(),
                        datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                        "python scripts/seed_noise.py " + shlex.join(sys.argv[1:] if argv is None else argv),
                    ],
                }
            )
        ),
        "",
        "## Per group",
        "",
        _markdown(summary_frame),
        "",
        *verdict,
        "## Per class",
        "",
        "Each class's AP over the group's seeds (mean +- sample standard deviation): the mAP "
        "is their mean, so a class whose AP swings between seeds carries the seed noise.",
        "",
        _markdown(per_class),
        "",
        "## Per run",
        "",
        _markdown(frame.drop(columns=ap_columns)),
        "",
    ]
    atomic_write_text(out, "\n".join(lines))
    print(f"{out} (+ .csv)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
