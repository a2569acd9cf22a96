"""The paper's figures for any checkpoint: camera views with projected 3D boxes, a bird's-eye view
(GT green, predictions blue, as Fig. 4), query locations of the strategies (Fig. 3), training curves
per-class AP bars and the temporal-stereo diagnostics of an eval. Every function writes one PNG of a fixed pixel size (``FIG_SIZE`` x ``DPI``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from smv2d.data.classes import class_names, palette  # noqa: E402
from smv2d.data.sample import Detections  # noqa: E402
from smv2d.geometry import box_corners, invert_se3  # noqa: E402
from smv2d.utils.io import atomic_path  # noqa: E402

DPI = 100
FIG_SIZE = (16.0, 9.0)  # inches: 1600 x 900 px
PALETTE = {**palette("av2"), **palette("nuscenes")}  # class name -> colour (the paper's \definecolor values)
EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def _save(fig, path: Path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=DPI, format="png")
    plt.close(fig)
    return path


def _draw_box(ax, corners_cam: np.ndarray, K: np.ndarray, size, color, dashed: bool) -> None:
    if (corners_cam[:, 2] <= 0.1).any():
        return  # partly behind the camera: skip rather than draw wrapped edges
    uv = corners_cam @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    w, h = size
    if uv[:, 0].max() < 0 or uv[:, 0].min() > w or uv[:, 1].max() < 0 or uv[:, 1].min() > h:
        return
    for a, b in EDGES:
        ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=color, lw=1.2, ls="--" if dashed else "-")


def camera_views(
    item: dict[str, Any], det: Detections, path: str | Path, score_threshold: float = 0.3, fmt: str = "nuscenes"
) -> Path:
    """All cameras of a sample with projected predictions (solid) and GT (dashed), coloured by the class of the
    dataset format's class set."""
    names = class_names(fmt)
    cur = item["current"]
    images = cur["images"].permute(0, 2, 3, 1).numpy()
    n = len(images)
    cols = 3 if n <= 6 else 4
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=FIG_SIZE)
    gt = item["gt"]
    keep = det.scores >= score_threshold
    for c, ax in enumerate(np.atleast_1d(axes).ravel()):
        ax.axis("off")
        if c >= n:
            continue
        h, w = images[c].shape[:2]
        ax.imshow(images[c])
        K = cur["intrinsics"][c].double().numpy()
        T = invert_se3(cur["cam_to_ego"][c].double().numpy())
        for centre, size, yaw, label, valid in zip(
            gt["centers"].numpy(), gt["sizes"].numpy(), gt["yaws"].numpy(), gt["labels"].numpy(), gt["valid"].numpy()
        ):
            if valid:
                corners = box_corners(centre, size, yaw) @ T[:3, :3].T + T[:3, 3]
                _draw_box(ax, corners, K, (w, h), PALETTE[names[label]], dashed=True)
        for centre, size, yaw, label in zip(det.centers[keep], det.sizes[keep], det.yaws[keep], det.labels[keep]):
            corners = box_corners(centre, size, yaw) @ T[:3, :3].T + T[:3, 3]
            _draw_box(ax, corners, K, (w, h), PALETTE[names[label]], dashed=False)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(cur["camera_names"][c], fontsize=9)
    fig.suptitle(f"{cur['token']}: predictions (solid, score >= {score_threshold:.2f}) and GT (dashed)", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def _bev_box(ax, centre, size, yaw, color, ls="-", lw=1.2):
    c = box_corners(centre, size, yaw)[[0, 1, 5, 4, 0], :2]
    ax.plot(c[:, 0], c[:, 1], color=color, ls=ls, lw=lw)


def bird_eye_view(
    item: dict[str, Any], det: Detections, path: str | Path, score_threshold: float = 0.3, extent: float = 55.0
) -> Path:
    """Top view of the ego frame: GT green, predictions blue (Fig. 4's colours)."""
    fig, ax = plt.subplots(figsize=FIG_SIZE)
    gt = item["gt"]
    for centre, size, yaw, valid in zip(
        gt["centers"].numpy(), gt["sizes"].numpy(), gt["yaws"].numpy(), gt["valid"].numpy()
    ):
        if valid:
            _bev_box(ax, centre, size, yaw, "green", lw=1.6)
    keep = det.scores >= score_threshold
    for centre, size, yaw in zip(det.centers[keep], det.sizes[keep], det.yaws[keep]):
        _bev_box(ax, centre, size, yaw, "blue")
    ax.plot([0], [0], marker=">", color="black", ms=10)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent * 9 / 16, extent * 9 / 16)
    ax.set_aspect("equal")
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    ax.plot([], [], color="green", label="ground truth")
    ax.plot([], [], color="blue", label=f"prediction (score >= {score_threshold:.2f})")
    ax.legend(loc="upper right")
    ax.set_title(f"bird's-eye view, {item['current']['token']}")
    return _save(fig, path)


def query_locations(
    item: dict[str, Any], points: dict[str, np.ndarray], path: str | Path, extent: float = 55.0
) -> Path:
    """Fig. 3: BEV positions of the queries of each strategy (e.g. fixed / mono / stereo) beside the GT."""
    names = list(points)
    fig, axes = plt.subplots(1, len(names), figsize=FIG_SIZE)
    gt = item["gt"]
    for ax, name in zip(np.atleast_1d(axes), names):
        for centre, size, yaw, valid in zip(
            gt["centers"].numpy(), gt["sizes"].numpy(), gt["yaws"].numpy(), gt["valid"].numpy()
        ):
            if valid:
                _bev_box(ax, centre, size, yaw, "green", lw=1.4)
        p = points[name]
        ax.scatter(p[:, 0], p[:, 1], s=6, c="red")
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
        ax.set_aspect("equal")
        ax.set_title(f"{name} ({len(p)} queries)")
    fig.suptitle("query locations (red) and GT boxes (green), ego frame")
    fig.tight_layout()
    return _save(fig, path)


def training_curves(log_path: str | Path, path: str | Path) -> Path:
    """Loss terms and learning rate against the iteration, from a run's metrics.jsonl."""
    records = [json.loads(line) for line in Path(log_path).read_text().splitlines() if line.strip()]
    it = [r["iteration"] for r in records]
    fig, (ax, ax_lr) = plt.subplots(2, 1, figsize=FIG_SIZE, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    keys = [k for k in records[0] if k.startswith("loss") and not k.startswith("d")]
    for k in keys:
        ax.plot(it, [r.get(k) for r in records], label=k)
    ax.set_yscale("log")
    ax.set_ylabel("loss")
    ax.legend()
    ax_lr.plot(it, [r["lr"] for r in records], color="black")
    ax_lr.set_ylabel("lr")
    ax_lr.set_xlabel("iteration")
    fig.suptitle(f"training curves: {log_path}")
    return _save(fig, path)


def per_class_ap(per_class: dict[str, float], path: str | Path, title: str = "per-class AP") -> Path:
    """Bars of the per-class AP (from metrics_summary.json), in the paper's class colours."""
    names = list(per_class)
    fig, ax = plt.subplots(figsize=FIG_SIZE)
    ax.bar(
        names, [per_class[n] for n in names], color=[PALETTE.get(n, (0.5, 0.5, 0.5)) for n in names], edgecolor="black"
    )
    ax.set_ylabel("AP")
    ax.set_ylim(0, max(1e-3, max(per_class.values(), default=0)) * 1.15)
    ax.tick_params(axis="x", rotation=30)
    ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def stereo_diagnostics(table_path: str | Path, path: str | Path, title: str = "temporal-stereo diagnostics") -> Path:
    """From an eval's diagnostics.csv (one row per GT-matched RoI): the depth-error CDFs of the mono prior, the
    eq. 9 prior and the stereo depth on RoIs with a correct history; the gate's c against how much closer the
    stereo depth was than the mono one; matching top-1 and window hits per camera; the velocity errors of the
    predicted velocities and of the matched displacement (where the table has them)."""
    import pandas as pd

    try:
        df = pd.read_csv(table_path)
    except pd.errors.EmptyDataError:  # no RoI overlapped a GT box
        df = pd.DataFrame()
    fig, axes = plt.subplots(2, 2, figsize=FIG_SIZE)
    axes = axes.flatten()
    if "history" not in df or df["dummy_mass"].notna().sum() == 0:
        for ax in axes:
            ax.text(0.5, 0.5, "no RoI with a memory (mono queries, or no history)", ha="center", transform=ax.transAxes)
        return _save(fig, path)
    df = df[df["dummy_mass"].notna()]
    good = df["in_previous"].astype(bool) & df["correct_match"].astype(bool) & df["history"].astype(bool)
    for name, colour in (("mono", "#dd8452"), ("prior", "#8172b3"), ("stereo", "#4c72b0")):
        err = np.sort((df.loc[good, f"depth_{name}"] - df.loc[good, "gt_depth"]).abs().to_numpy())
        if len(err):
            axes[0].plot(
                err,
                np.arange(1, len(err) + 1) / len(err),
                color=colour,
                label=f"{name} (median {np.median(err):.2f} m)",
            )
    axes[0].set_xlim(0, 15)
    axes[0].set_xlabel("|depth - GT depth| (m)")
    axes[0].set_ylabel("fraction of RoIs")
    axes[0].set_title(f"depth error CDF, RoIs with a correct history ({int(good.sum())})")
    if good.any():
        axes[0].legend()
    hist = df["history"].astype(bool)
    gain = (df["depth_mono"] - df["gt_depth"]).abs() - (df["depth_stereo"] - df["gt_depth"]).abs()
    axes[1].scatter(
        gain[hist], df.loc[hist, "confidence"], s=6, alpha=0.5, c=np.where(good[hist], "#4c72b0", "#c44e52")
    )
    axes[1].axvline(0, color="gray", lw=0.8)
    axes[1].set_xlabel("mono error - stereo error (m; > 0: stereo closer)")
    axes[1].set_ylabel("gate confidence c")
    axes[1].set_title("gate vs. which depth was closer (blue: correct history, red: wrong match)")
    present = df["in_previous"].astype(bool)
    inside = (df["gt_depth"] >= df["window_lo"]) & (df["gt_depth"] <= df["window_hi"])
    cams = sorted(df["camera"].unique())
    top1 = [df.loc[present & (df["camera"] == c), "correct_match"].astype(bool).mean() for c in cams]
    hits = [inside[good & (df["camera"] == c)].mean() for c in cams]
    x = np.arange(len(cams))
    axes[2].bar(x - 0.2, top1, width=0.4, label="matching top-1 (objects in both frames)", color="#55a868")
    axes[2].bar(x + 0.2, hits, width=0.4, label="GT depth inside the window (correct history)", color="#8172b3")
    axes[2].set_xticks(x, [f"camera {c}" for c in cams])
    axes[2].set_ylim(0, 1.2)  # room for the legend above the bars
    axes[2].legend(fontsize=8, loc="upper center", ncol=2)
    axes[2].set_title("per camera")
    _velocity_panel(axes[3], df, good)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _velocity_panel(ax, df, good) -> None:
    """CDFs of |v - v_GT| (m/s) on correct-history RoIs: the predicted velocities (moving / static objects) and
    the matched displacement over dt (moving objects)."""
    if "pred_vx" not in df or not good.any():
        ax.text(0.5, 0.5, "no velocity columns in the table", ha="center", transform=ax.transAxes)
        return
    moving = df["moving"].astype(bool)
    gt = df[["gt_vx", "gt_vy"]].to_numpy()
    curves = [
        ("predicted, moving", "pred", good & moving, "#c44e52", "-"),
        ("predicted, static", "pred", good & ~moving, "#c44e52", "--"),
    ]
    if "disp_vx" in df:
        curves.append(("matched displacement, moving", "disp", good & moving, "#4c72b0", "-"))
    for label, kind, mask, colour, style in curves:
        v = df.loc[mask, [f"{kind}_vx", f"{kind}_vy"]].to_numpy()
        err = np.sort(np.linalg.norm(v - gt[mask.to_numpy()], axis=1))
        if len(err):
            ax.plot(
                err,
                np.arange(1, len(err) + 1) / len(err),
                color=colour,
                ls=style,
                label=f"{label} (median {np.median(err):.1f})",
            )
    ax.set_xlim(0, 12)
    ax.set_xlabel("|v - v_GT| (m/s)")
    ax.set_title("velocity error CDF, correct history")
    ax.legend(fontsize=8)


def per_class_from_summary(summary_path: str | Path) -> dict[str, float]:
    s = json.loads(Path(summary_path).read_text())
    if "mean_dist_aps" in s:  # nuScenes
        return {k: float(v) for k, v in s["mean_dist_aps"].items()}
    return {k: float(v) for k, v in s["per_category_AP"].items()}  # AV2


__all__: Sequence[str] = [
    "camera_views",
    "bird_eye_view",
    "query_locations",
    "training_curves",
    "per_class_ap",
    "stereo_diagnostics",
    "per_class_from_summary",
    "DPI",
    "FIG_SIZE",
]
