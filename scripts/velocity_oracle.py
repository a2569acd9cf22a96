"""How good a velocity does temporal stereo need? (ours; docs/experiments/motion.md, "The velocity link".)

One trained checkpoint (default: `make demo`'s, work_dirs/synth-cpu-stereo/latest.pth) evaluated with the velocity its
motion compensation follows (`model.motion_velocity`) swapped at test time: the predicted one (as trained), a
tracker's, the GT one (an oracle) and the GT one with Gaussian noise, plus the paper's static-world warp. Writes
reports/velocity_oracle.md / .csv and reports/figures/velocity_oracle.png.

    python scripts/velocity_oracle.py [--checkpoint work_dirs/synth-cpu-stereo/latest.pth]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

NOISES = (0.25, 0.5, 1.0, 2.0)


def variants() -> dict[str, list[str]]:
    oracle = ["model.motion_velocity=oracle"]
    out = {
        "predicted velocity (as trained)": [],
        "static world (the paper's warp)": ["model.motion_compensation=false"],
        "tracker's velocity": ["model.motion_velocity=track"],
        "GT velocity (oracle)": oracle,
    }
    out.update({f"GT velocity + {n} m/s noise": [*oracle, f"model.oracle_velocity_noise={n}"] for n in NOISES})
    return out


def plot(frame, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from smv2d.report.ablation import save_figure

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    noise = [0.0, *NOISES]
    oracle_rows = frame.iloc[3 : 3 + len(noise)]
    for subset, name, colour in (
        ("history", "all", "k"),
        ("static", "static", "tab:blue"),
        ("moving", "moving", "tab:red"),
    ):
        column = f"stereo / mono {subset}"
        ax.plot(noise, oracle_rows[column], "o-", color=colour, label=f"GT velocity + noise, {name}")
        ax.axhline(frame[column].iloc[0], color=colour, ls="--", lw=0.8, label=f"predicted velocity, {name}")
    ax.axhline(0.7, color="grey", ls=":", lw=1.0, label="target 0.7x (issue 12)")
    ax.set_xlabel("noise on the GT velocity the compensation follows (m/s, each component)")
    ax.set_ylabel("median stereo / mono depth error\n(correct-history RoIs)")
    ax.legend(fontsize=6, ncol=2)
    return save_figure(fig, path, title)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("work_dirs/synth-cpu-stereo/latest.pth"))
    parser.add_argument("--work-dir", type=Path, default=Path("work_dirs/velocity_oracle"))
    parser.add_argument("--report-dir", type=Path, default=Path("reports"))
    args = parser.parse_args(argv)
    if not args.checkpoint.is_file():
        print(
            f"{args.checkpoint}: no such checkpoint; train one first (make demo, or smv2d train synth-cpu-image, "
            "then smv2d train synth-cpu-stereo)",
            file=sys.stderr,
        )
        return 2
    from smv2d.ablation.variants import run_variants
    from smv2d.report.variants import write_variants_report

    frame, provenance = run_variants(args.checkpoint, variants(), args.work_dir)
    title = "Temporal stereo against the velocity it follows (test-time oracle; ours)"
    figure = plot(frame, args.report_dir / "figures" / "velocity_oracle.png", title)
    intro = [
        "Not a table of the paper. One checkpoint, evaluated once per row; only the velocity that the motion "
        "compensation (`model.motion_compensation`, ours: the previous centre and the warp of eq. 14 follow the "
        "matched object's velocity x dt) reads is changed, at test time (`model.motion_velocity`, "
        "`model.oracle_velocity_noise`); the network was trained with its own predicted velocities. The GT "
        "velocity is that of each previous RoI's GT object (an upper bound: it reads the ground truth).",
    ]
    command = f"python scripts/velocity_oracle.py --checkpoint {args.checkpoint}"
    path = write_variants_report(
        frame,
        provenance,
        args.report_dir / "velocity_oracle.md",
        title,
        intro,
        command,
        figure=f"figures/{figure.name}",
    )
    print(f"{path} (+ .csv, {figure})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
