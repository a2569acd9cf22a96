"""`reports/bench.md` / `bench.csv` (+ a scaling plot) from one `smv2d bench` run: only measured values,
labelled with device, threads, versions and commit; the paper's FPS figures beside ours, marked as the paper's."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import pandas as pd

from smv2d.report.metrics import _fmt, _markdown
from smv2d.utils.io import atomic_path, atomic_write_text

PAPER_FPS = (
    "3.9 (full pipeline) / 19.4 (3D stage from 2D proposals), StereoMV2D-S R50 1600x640 on an RTX3090, fp32 "
    "(Table I); MV2D 25.3 vs StereoMV2D 19.4 FPS 3D-only = +30 % time for stereo (Sec. IV)"
)
"""The paper's speed figures, quoted (not measured here)."""
TARGETS = {"stereo_overhead_3d": 0.10, "stereo_share_3d": 0.10, "stereo_share_train_memory": 0.05}
"""This project's targets (issue 7): stereo costs at most +10 % 3D-stage time, at most 10 % of the 3D stage
and 5 % of peak training memory."""


def _pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:+.1f} %"


def _share(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f} %"


def _ratio(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def _module_frame(results: Mapping[str, Any]) -> pd.DataFrame:
    """One row per module, in the order the bench gave (``results["module_order"]``: the pipeline's)."""
    names = list(results["variants"])
    main = results["variants"][names[0]]["modules"]
    total = main["full pipeline"]["median_ms"]
    rows = []
    for module in results.get("module_order") or list(main):
        rec = {"module": module}
        for n in names:
            m = results["variants"][n]["modules"].get(module)
            cached = n != names[0] and (
                module in ("backbone", "FPN", "2D detector", "full pipeline") or module.startswith("2D:")
            )
            rec[f"{n} median ms"] = "(memoised)" if cached else (round(m["median_ms"], 2) if m else None)
            if n == names[0]:
                rec["p10-p90 ms"] = f"{m['p10_ms']:.2f}-{m['p90_ms']:.2f}" if m else None
                rec["share of frame"] = _share(m["median_ms"] / total) if m else None
        rows.append(rec)
    return pd.DataFrame(rows)


def write_bench_report(results: Mapping[str, Any], out_dir: Path) -> dict[str, Path]:
    out_dir = Path(out_dir)
    prov, ratios = results["provenance"], results["ratios"]
    lines = [
        f"# Benchmark: {prov['preset']} at {prov['image_size']} on {prov['device']}",
        "",
        "Every number below was measured in one `smv2d bench` run (variants interleaved frame by frame); "
        "the paper's figures are quoted where marked.",
        "",
        "## Provenance",
        "",
        _markdown(pd.DataFrame({"Field": list(prov), "Value": [_fmt(v) for v in prov.values()]})),
        "",
        "The 2D detector's rows: the whole detector, its parts (Faster R-CNN's RPN and box head, inside the "
        "detector's time) and the proposal rules (score, size, NMS, top-k: select_proposals on the detector's own "
        "boxes, outside the pipeline's timed frame). "
        "The 2D detector runs on every frame, but the 3D stage is given "
        f"{prov['rois_per_frame']} fixed random RoIs per frame (so its load does not depend on untrained "
        "weights). Memory is the peak allocated above the resident weights (CUDA max allocated; on a CPU the "
        "allocator's peak from the profiler's allocation events).",
        "",
        "## Headline",
        "",
    ]
    head = [
        ("FPS, full pipeline (ours)", f"{ratios['fps_full']:.2f}"),
        ("FPS, 3D stage from given 2D proposals (ours)", f"{ratios['fps_3d']:.2f}"),
        ("FPS (paper, quoted)", PAPER_FPS),
        (
            "stereo overhead: 3D-stage time, mixed vs MV2D (query=mono) (ours; target <= +10 %; paper +30 %)",
            _pct(ratios.get("stereo_overhead_3d")),
        ),
        (
            "stereo overhead: its extra 3D-stage time as a share of the full pipeline (ours)",
            _pct(ratios.get("stereo_overhead_full")),
        ),
        (
            "stereo branch (MASM + RTSM + gating) share of the 3D-stage latency (ours; target <= 10 %)",
            _share(ratios.get("stereo_share_3d")),
        ),
        (
            "stereo branch share of peak training-step memory, (mixed - mono) / mixed (ours; target <= 5 %)",
            _share(ratios.get("stereo_share_train_memory")),
        ),
        ("RoI-centre vs entire-RoI stereo: RTSM time ratio (ours)", _ratio(ratios.get("centre_vs_roi_time"))),
        (
            "RoI-centre vs entire-RoI stereo: training-memory ratio (ours; paper ~12000M / ~15500M = 0.77)",
            _ratio(ratios.get("centre_vs_roi_train_memory")),
        ),
    ]
    verdicts = [
        f"{k}: {'met' if ratios.get(k, math.nan) <= v else 'missed'}"
        for k, v in TARGETS.items()
        if isinstance(ratios.get(k), float) and not math.isnan(ratios[k])
    ]
    lines += [
        _markdown(pd.DataFrame(head, columns=["Quantity", "Value"])),
        "",
        "Targets: " + ("; ".join(verdicts) if verdicts else "not evaluated (no stereo variant)") + ".",
        "",
        "## Per-module latency",
        "",
        _markdown(_module_frame(results)),
        "",
        'MASM includes the RoI embedding; "RoI features + PE" includes RoIAlign; the 3D stage is everything '
        "after the 2D proposals (RoI features, queries, matching, stereo, gating, decoder, heads, "
        "post-processing, memory). The variants differ from the main model in the 3D stage only, so their "
        "backbone and 2D detector outputs are memoised and their 3D stage is timed, interleaved with the "
        "main model's frames.",
        "",
        "## Peak memory (MiB above the weights)",
        "",
        "A training step is measured from a zero-grad state, so its peak includes the gradient buffers.",
        "",
        _markdown(
            pd.DataFrame(
                [
                    {
                        "variant": n,
                        "inference": "-" if math.isnan(m["inference_mb"]) else round(m["inference_mb"], 1),
                        "training step": round(m["train_step_mb"], 1),
                    }
                    for n, m in results["memory"].items()
                ]
            )
        ),
        "",
    ]
    if results["scaling_rois"]:
        lines += [
            "## 3D-stage latency against the number of RoIs",
            "",
            _markdown(
                pd.DataFrame(
                    [
                        {
                            "RoIs per frame": r["rois"],
                            "median ms": round(r["median_ms"], 2),
                            "p10-p90 ms": f"{r['p10_ms']:.2f}-{r['p90_ms']:.2f}",
                        }
                        for r in results["scaling_rois"]
                    ]
                )
            ),
            "",
        ]
    if results["scaling_depths"]:
        lines += [
            "## 3D-stage latency against D (stereo depth hypotheses)",
            "",
            _markdown(
                pd.DataFrame(
                    [
                        {
                            "D": r["D"],
                            "median ms": round(r["median_ms"], 2),
                            "p10-p90 ms": f"{r['p10_ms']:.2f}-{r['p90_ms']:.2f}",
                        }
                        for r in results["scaling_depths"]
                    ]
                )
            ),
            "",
        ]
    if results["sweep"]:
        sweep = pd.DataFrame(results["sweep"])
        bins = int(sweep["dense_bins"].iloc[0])
        depths = int(results["provenance"]["stereo_depths"])
        holds = sweep[(sweep["time_ratio"] > 1) & (sweep["memory_ratio"] > 1)]
        fails = sweep[(sweep["time_ratio"] <= 1) | (sweep["memory_ratio"] <= 1)]
        lines += [
            "## RoI-level cost volume vs a dense plane sweep",
            "",
            f"Dense reference: every stride-s feature pixel of every view swept over {bins} depth planes in "
            "[1, 61] m, the same relative resolution as RTSM's D hypotheses in [d/alpha, alpha d] "
            f"(ratio alpha^(2/(D-1)) between neighbours), warped into the previous frame, sampled, correlated "
            "and regularised by the same 3D CNN; built one view at a time. RoI: RTSM on M RoIs (7x7, D "
            "hypotheses around each prior). Same random features (the preset's channels), inference, no "
            "gradients. Ratios > 1 mean the RoI method is cheaper.",
            "",
            _markdown(sweep.round(3)),
            "",
            f"The saving holds (both ratios > 1) in {len(holds)} of {len(sweep)} settings"
            + (
                f"; it does not in {len(fails)}: "
                + ", ".join(f"{r.image_size} s{r.stride} {r.rois} RoIs" for r in fails.itertuples())
                if len(fails)
                else ""
            )
            + f". It comes from the depth prior (D hypotheses instead of {bins} planes), not from fewer pixels: "
            + "; ".join(
                f"at {r.image_size} stride {r.stride} with {r.rois} RoIs, RTSM samples "
                f"{r.roi_pixel_depths // depths} RoI pixels x {depths} depths = {r.roi_pixel_depths} "
                f"against {r.dense_pixel_depths // bins} feature pixels x {bins} planes = {r.dense_pixel_depths}"
                for r in sweep.iloc[[0, -1]].itertuples()
            )
            + ".",
            "",
        ]
    files = {"md": out_dir / "bench.md", "csv": out_dir / "bench.csv"}
    plot = _plot(results, out_dir / "figures" / "bench_scaling.png")
    if plot:
        files["plot"] = plot
        lines += [f"![3D-stage scaling](figures/{plot.name})", ""]
    atomic_write_text(files["md"], "\n".join(lines))
    atomic_write_text(files["csv"], _csv(results).to_csv(index=False))
    return files


def _csv(results: Mapping[str, Any]) -> pd.DataFrame:
    prov = results["provenance"]
    rows = []
    for n, v in results["variants"].items():
        for module, m in v["modules"].items():
            rows.append({"section": "latency", "variant": n, "item": module, **m})
        rows.append(
            {"section": "memory", "variant": n, "item": "inference_mb", "value": results["memory"][n]["inference_mb"]}
        )
        rows.append(
            {"section": "memory", "variant": n, "item": "train_step_mb", "value": results["memory"][n]["train_step_mb"]}
        )
    for r in results["scaling_rois"]:
        rows.append({"section": "scaling_rois", "variant": prov["preset"], "item": r["rois"], **r})
    for r in results["scaling_depths"]:
        rows.append({"section": "scaling_depths", "variant": prov["preset"], "item": r["D"], **r})
    for r in results["sweep"]:
        rows.append(
            {
                "section": "cost_volume",
                "variant": prov["preset"],
                "item": f"{r['image_size']} s{r['stride']} M{r['rois']}",
                **r,
            }
        )
    for k, v in results["ratios"].items():
        rows.append({"section": "ratio", "variant": prov["preset"], "item": k, "value": v})
    df = pd.DataFrame(rows)
    for k in ("device", "threads", "torch", "torchvision", "commit", "date", "image_size"):
        df[k] = prov[k]
    return df


def _plot(results: Mapping[str, Any], path: Path) -> Path | None:
    if not results["scaling_rois"]:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("RoIs per frame", "rois", results["scaling_rois"])]
    if results["scaling_depths"]:
        panels.append(("D (stereo depth hypotheses)", "D", results["scaling_depths"]))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (label, key, rows) in zip(axes[0], panels):
        x = [r[key] for r in rows]
        ax.plot(x, [r["median_ms"] for r in rows], "o-", color="#4c72b0")
        ax.fill_between(x, [r["p10_ms"] for r in rows], [r["p90_ms"] for r in rows], color="#4c72b0", alpha=0.2)
        ax.set_xlabel(label)
        ax.set_ylabel("3D-stage latency (ms)")
        ax.grid(alpha=0.3)
    prov = results["provenance"]
    fig.suptitle(f"{prov['preset']} {prov['image_size']}, {prov['device']} (median, p10-p90)", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path
