"""Diagnostics of the temporal-stereo chain ((2D proposals ->) matching -> prior -> window -> stereo depth -> gate), measured
against ground truth on the RoIs that overlap a GT box (IoU >= 0.5, same view; identities from the GT
track ids, see ``smv2d.model.supervision``).

Per RoI (``roi_records``): its camera, the GT camera depth of its object and whether the object moves,
whether the object was among the previous frame's RoIs, whether the top-1 match n* is the same object,
the dummy mass, the search window, the confidence c, and the camera depth of the mono prior, the eq. 9
prior, the stereo depth and the fused reference. ``summarise`` turns them into the numbers written to
metrics_summary.json / metrics.md; every name says whether it is a median or a mean.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import torch
from scipy.stats import rankdata
from torchvision.ops import box_iou

from smv2d.model.geometry import camera_depth
from smv2d.model.moving_head import MOVING_SPEED
from smv2d.model.roi_heading import ray_azimuth

ESTIMATES = ("mono", "prior", "stereo", "fused", "final")
"""The depths compared with GT: the mono prior, the eq. 9 prior, the stereo depth, the fused reference point
(eq. 16: where the decoder starts) and the final box centre (what the decoder made of it)."""


def _camera_depth(points: torch.Tensor, cam_to_ego: torch.Tensor) -> np.ndarray:
    return camera_depth(points.double(), cam_to_ego.double()).numpy()


def roi_records(aux: dict[str, Any], item: dict[str, Any], sample: int) -> pd.DataFrame:
    """One row per RoI of a frame that overlaps a GT box (the model's ``aux`` on CPU, the loader item)."""
    gt_index = aux["gt_index"]
    rows = (gt_index >= 0).nonzero(as_tuple=True)[0]
    if len(rows) == 0:
        return pd.DataFrame()
    c2e = item["current"]["cam_to_ego"][aux["views"][rows]]
    g = gt_index[rows]
    centres, velocities = item["gt"]["centers"][g], item["gt"]["velocities"][g]
    out = {
        "sample": sample,
        "camera": aux["views"][rows].numpy(),
        "identity": aux["identity"][rows].numpy(),
        "gt_depth": _camera_depth(centres, c2e),
        "moving": (torch.nan_to_num(velocities).norm(dim=1) > MOVING_SPEED).numpy(),
        "depth_mono": _camera_depth(aux["p_mono"][rows], c2e),
    }
    if "p_ref" in aux:
        out["depth_fused"] = _camera_depth(aux["p_ref"][rows], c2e)
    if "centre" in aux:
        out["depth_final"] = _camera_depth(aux["centre"][rows], c2e)
    if "A" in aux:
        A = aux["A"][rows]
        out.update(
            in_previous=aux["identity_in_memory"][rows].numpy(),
            correct_match=(aux["matched_identity"][rows] == aux["identity"][rows]).numpy(),
            dummy_mass=A[:, -1].numpy(),
            history=aux["history"][rows].numpy(),
            confidence=aux["confidence"][rows].numpy(),
            depth_prior=aux["prior_depth"][rows].numpy(),
            gt_speed=torch.nan_to_num(velocities).norm(dim=1).numpy(),
            matched_speed=aux["matched_speed"][rows].numpy(),
            depth_stereo=aux["stereo_depth"][rows].numpy(),
            window_lo=aux["window"][rows, 0].numpy(),
            window_hi=aux["window"][rows, 1].numpy(),
        )
        if "parallax" in aux:  # the source-RoI cells between the window's ends (what the sweep can resolve)
            out["parallax"] = aux["parallax"][rows].numpy()
    if "moving_prob" in aux:  # ours (model.moving_head_loss_weight)
        out["moving_prob"] = aux["moving_prob"][rows].double().numpy()
    if "roi_heading" in aux and "heading_directed" in aux:  # ours (model.roi_heading_loss_weight)
        alpha = item["gt"]["yaws"][g].double() - ray_azimuth(centres.double(), c2e.double())
        cos = (aux["roi_heading"][rows].double() * torch.stack([alpha.sin(), alpha.cos()], dim=-1)).sum(-1)
        out.update(roi_heading_cos=torch.where(aux["heading_directed"][rows], cos, torch.nan).numpy())
    if "velocity" in aux:  # the velocity link: the query's predicted velocity, and the matched displacement
        v_gt = torch.nan_to_num(velocities).double()
        out.update(
            gt_vx=v_gt[:, 0].numpy(),
            gt_vy=v_gt[:, 1].numpy(),
            pred_vx=aux["velocity"][rows, 0].double().numpy(),
            pred_vy=aux["velocity"][rows, 1].double().numpy(),
        )
        if "matched_centre" in aux:
            disp = (aux["centre"][rows, :2] - aux["matched_centre"][rows, :2]).double() / aux["dt"][rows, None].double()
            out.update(disp_vx=disp[:, 0].numpy(), disp_vy=disp[:, 1].numpy())
    return pd.DataFrame(out)


PROPOSAL_IOU = 0.5
"""A GT 2D box counts as found when a proposal of its view overlaps it at this IoU."""


def proposal_counts(aux: dict[str, Any], item: dict[str, Any], min_size: float) -> dict[str, int]:
    """The chain's first link on one frame: the 2D proposals the 3D stage received (``aux`` boxes / views, at
    evaluation no GT added) against the frame's GT 2D boxes (the loader item's, per view). Counts, summed over the
    split by ``proposal_summary``; ``min_size``: the proposal rule's minimum box side (``model.min_proposal_size``),
    GT boxes under it cannot be found by any detector."""
    counts = dict(views=0, proposals=0, proposals_on_gt=0, gt=0, gt_found=0, gt_min_size=0, gt_min_size_found=0)
    for v, gt in enumerate(item["boxes2d"]):
        props = aux["boxes"][aux["views"] == v].double()
        gt = gt.double()
        counts["views"] += 1
        counts["proposals"] += len(props)
        counts["gt"] += len(gt)
        if len(gt) == 0:
            continue
        big = (gt[:, 2:] - gt[:, :2]).min(dim=1).values >= min_size
        counts["gt_min_size"] += int(big.sum())
        if len(props) == 0:
            continue
        iou = box_iou(gt, props)
        found = iou.max(dim=1).values >= PROPOSAL_IOU
        counts["gt_found"] += int(found.sum())
        counts["gt_min_size_found"] += int((found & big).sum())
        counts["proposals_on_gt"] += int((iou.max(dim=0).values >= PROPOSAL_IOU).sum())
    return counts


def proposal_summary(counts: list[dict[str, int]]) -> dict[str, Any]:
    """The ``proposals`` section of the diagnostics: recall of the GT 2D boxes (all, and those the size rule
    allows), the share of proposals on a GT box, and proposals per view."""
    total = {k: sum(c[k] for c in counts) for k in (counts[0] if counts else {})}
    if not total or not total["views"]:
        return {}
    ratio = lambda a, b: float(total[a] / total[b]) if total[b] else None  # noqa: E731
    out = {
        "per_view_mean": total["proposals"] / total["views"],
        "gt_boxes": total["gt"],
        "recall_iou50": ratio("gt_found", "gt"),
        "recall_iou50_min_size": ratio("gt_min_size_found", "gt_min_size"),
        "precision_iou50": ratio("proposals_on_gt", "proposals"),
    }
    return {k: _round(v) for k, v in out.items()}


def auc(scores: np.ndarray, positive: np.ndarray) -> float | None:
    """Area under the ROC curve (Mann-Whitney U from ranks; ties count half); None without both classes."""
    positive = positive.astype(bool)
    n1, n0 = int(positive.sum()), int((~positive).sum())
    if n1 == 0 or n0 == 0:
        return None
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _stat(values: pd.Series, how: str) -> float | None:
    v = values.dropna()
    if len(v) == 0:
        return None
    return float(v.median() if how == "median" else v.mean())


def _flag(df: pd.DataFrame, name: str) -> np.ndarray:
    """A boolean column where NaN (a frame without memory: a scene start) reads False."""
    return df[name].fillna(False).to_numpy(bool) if name in df else np.zeros(len(df), dtype=bool)


def depth_error_table(df: pd.DataFrame) -> pd.DataFrame:
    """Median and mean |depth - GT depth| (m) of each estimate on each subset of RoIs."""
    errors = {e: (df[f"depth_{e}"] - df["gt_depth"]).abs() for e in ESTIMATES if f"depth_{e}" in df}
    subsets = {"all RoIs": np.ones(len(df), dtype=bool)}
    if "history" in df:
        memory = df["dummy_mass"].notna().to_numpy()
        subsets["RoIs with a memory"] = memory
        correct = _flag(df, "in_previous") & _flag(df, "correct_match") & _flag(df, "history")
        subsets["correct history"] = correct
        subsets["correct history, static"] = correct & ~df["moving"].to_numpy(bool)
        subsets["correct history, moving"] = correct & df["moving"].to_numpy(bool)
        subsets["new objects"] = memory & ~_flag(df, "in_previous")
        for cam in sorted(df["camera"].unique()):
            subsets[f"correct history, camera {cam}"] = correct & (df["camera"] == cam).to_numpy()
    records = []
    for name, mask in subsets.items():
        rec: dict[str, Any] = {"subset": name, "RoIs": int(mask.sum())}
        for e, err in errors.items():
            rec[f"median {e}"] = _round(_stat(err[mask], "median"))
            rec[f"mean {e}"] = _round(_stat(err[mask], "mean"))
        records.append(rec)
    return pd.DataFrame(records)


def summarise(df: pd.DataFrame) -> dict[str, Any]:
    """The diagnostics section of metrics_summary.json."""
    if df.empty:
        return {"rois_with_gt": 0}
    out: dict[str, Any] = {"rois_with_gt": int(len(df))}
    if "history" in df:
        full = df
        df = df[df["dummy_mass"].notna()]  # frames with a memory (not a scene start)
        present, hist, correct = _flag(df, "in_previous"), _flag(df, "history"), _flag(df, "correct_match")
        good = present & correct & hist
        gt, lo, hi = df["gt_depth"].to_numpy(), df["window_lo"].to_numpy(), df["window_hi"].to_numpy()
        inside = (gt >= lo) & (gt <= hi)
        out.update(
            {
                "rois_with_memory": int(len(df)),
                "objects_in_both_frames": int(present.sum()),
                "matching_top1_accuracy": float(correct[present].mean()) if present.any() else None,
                "new_object_dummy_auc": auc(df["dummy_mass"].to_numpy(), ~present),
                "history_rate": float(hist.mean()),
                "history_rate_new_objects": float(hist[~present].mean()) if (~present).any() else None,
                "history_rate_objects_in_both_frames": float(hist[present].mean()) if present.any() else None,
                "window_hit_rate_correct_history": float(inside[good].mean()) if good.any() else None,
                "window_hit_rate_history": float(inside[hist].mean()) if hist.any() else None,
            }
        )
        stereo_err = np.abs(df["depth_stereo"].to_numpy() - gt)
        mono_err = np.abs(df["depth_mono"].to_numpy() - gt)
        out["branch"] = branch_summary(present & correct, hist, stereo_err, mono_err)
        closer = stereo_err < mono_err
        c = df["confidence"].to_numpy()
        out["gate"] = {
            "mean_c_history": float(c[hist].mean()) if hist.any() else None,
            "mean_c_stereo_closer": float(c[hist & closer].mean()) if (hist & closer).any() else None,
            "mean_c_mono_closer": float(c[hist & ~closer].mean()) if (hist & ~closer).any() else None,
            "stereo_closer_rate": float(closer[hist].mean()) if hist.any() else None,
            "auc_c_stereo_closer": auc(c[hist], closer[hist]) if hist.any() else None,
            # what a motion-aware gate could read: does a speed tell "mono closer" apart (0.5: no)?
            "auc_gt_speed_mono_closer": auc(df["gt_speed"].to_numpy()[hist], ~closer[hist]) if hist.any() else None,
            "auc_matched_speed_mono_closer": auc(df["matched_speed"].to_numpy()[hist], ~closer[hist])
            if hist.any()
            else None,
        }
        df = full
    if "pred_vx" in df:
        out["velocity"] = velocity_summary(df)
    if "moving_prob" in df:  # ours: the moving head
        p, moving = df["moving_prob"].to_numpy(), df["moving"].to_numpy(bool)
        out["moving_head"] = {
            "auc_moving": auc(p, moving),
            "called_moving_rate": float((p > 0.5).mean()),
            "accuracy": float(((p > 0.5) == moving).mean()),
            "recall_moving": float((p[moving] > 0.5).mean()) if moving.any() else None,
            "false_moving_rate_static": float((p[~moving] > 0.5).mean()) if (~moving).any() else None,
        }
    if "roi_heading_cos" in df and df["roi_heading_cos"].notna().any():  # the RoI heading head (ours)
        cos = df["roi_heading_cos"].dropna().to_numpy()
        out["roi_heading"] = {
            "rois": int(len(cos)),
            "front_back_accuracy": float((cos > 0).mean()),
            "median_error_rad": float(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))),
        }
    out["depth_errors_m"] = depth_error_table(df).to_dict(orient="records")
    return {k: ({kk: _round(vv) for kk, vv in v.items()} if isinstance(v, dict) else _round(v)) for k, v in out.items()}


def branch_summary(matched: np.ndarray, history: np.ndarray, stereo_err: np.ndarray, mono_err: np.ndarray) -> dict:
    """What the stereo branch gives the RoIs whose top-1 match is right (the object in both frames), with or without
    history: the stereo depth where it gave history, the mono prior where it fell back (eq. 20). The depth-error table's
    "correct history" rows leave out the RoIs the branch declined; these numbers do not."""
    if not matched.any():
        return {}
    branch = np.where(history, stereo_err, mono_err)[matched]
    mono = float(np.median(mono_err[matched]))
    return {
        "correct_match_rois": int(matched.sum()),
        "correct_match_history_rate": float(history[matched].mean()),
        "median_depth_err_branch_correct_match": float(np.median(branch)),
        "median_depth_err_mono_correct_match": mono,
        "branch_to_mono_correct_match": float(np.median(branch) / mono) if mono > 0 else None,
    }


def velocity_summary(df: pd.DataFrame) -> dict[str, Any]:
    """The velocity link (m/s): the median |v - v_GT| of the queries' predicted velocities and, where the RoI
    has a correct history, of the matched displacement (centre_t minus the ego-aligned matched previous centre,
    over dt: how a tracker estimates velocity); static / moving; and how well each speed tells moving objects
    apart (AUC; 0.5: not at all). The motion compensation and the motion-aware gate read the predicted one."""
    gt = df[["gt_vx", "gt_vy"]].to_numpy()
    moving = df["moving"].to_numpy(bool)
    pred = df[["pred_vx", "pred_vy"]].to_numpy()
    out: dict[str, Any] = {}

    def medians(name: str, v: np.ndarray, mask: np.ndarray) -> None:
        err = np.linalg.norm(v - gt, axis=1)
        for part, m in (("static", mask & ~moving), ("moving", mask & moving)):
            out[f"median_err_{name}_{part}"] = float(np.median(err[m])) if m.any() else None
        speed = np.linalg.norm(v, axis=1)
        out[f"auc_{name}_speed_moving"] = auc(speed[mask], moving[mask]) if mask.any() else None

    everything = np.ones(len(df), dtype=bool)
    medians("predicted", pred, everything)
    if "disp_vx" in df:
        good = _flag(df, "in_previous") & _flag(df, "correct_match") & _flag(df, "history")
        out["correct_history_rois"] = int(good.sum())
        medians("predicted_correct_history", pred, good)
        medians("displacement_correct_history", df[["disp_vx", "disp_vy"]].to_numpy(), good)
    return out


def _round(v: Any, digits: int = 4) -> Any:
    return round(v, digits) if isinstance(v, float) else v


def _scalars(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary's scalars, its sections' flattened as ``section.name``."""
    scalars = {k: v for k, v in summary.items() if not isinstance(v, (dict, list))}
    for section in ("proposals", "branch", "gate", "velocity", "moving_head", "roi_heading"):
        scalars.update({f"{section}.{k}": v for k, v in (summary.get(section) or {}).items()})
    return scalars


def markdown(summary: dict[str, Any]) -> list[str]:
    """The diagnostics section of metrics.md."""
    from smv2d.report.metrics import _frame, _markdown

    lines = [
        "## Temporal-stereo diagnostics",
        "",
        "RoIs overlapping a GT box (IoU >= 0.5, same view); identities from the GT track ids. Depths are "
        'camera depths of the object centre; errors in metres. "Correct history": the object was among '
        "the previous RoIs, the top-1 match is that object and the RoI was given history. `proposals.*`: the 2D "
        "proposals the 3D stage received against all GT 2D boxes of the frame (found: IoU >= 0.5 in the same "
        "view; `min_size`: the boxes the proposal size rule allows).",
        "",
    ]
    scalars = _scalars(summary)
    lines += [_markdown(_frame({"Diagnostic": list(scalars), "Value": list(scalars.values())})), ""]
    if summary.get("depth_errors_m"):
        lines += ["### Depth errors (m)", "", _markdown(_frame(summary["depth_errors_m"])), ""]
    return lines


LOG_WIDTH = 170
"""Columns of the depth-error table when ``smv2d eval`` writes to a file or a pipe (not a terminal)."""


def print_summary(summary: dict[str, Any], console=None) -> None:
    """The diagnostics as rich tables (``smv2d eval``)."""
    from rich.console import Console
    from rich.table import Table

    from smv2d.report.metrics import _fmt

    console = console or Console()
    scalars = _scalars(summary)
    table = Table(title="Temporal-stereo diagnostics (RoIs overlapping a GT box)")
    table.add_column("Diagnostic")
    table.add_column("Value", justify="right")
    for k, v in scalars.items():
        table.add_row(k, _fmt(v))
    console.print(table)
    rows = summary.get("depth_errors_m") or []
    if rows:
        errors = Table(title="Depth errors (m; median / mean of |camera depth - GT|)")
        for c in rows[0]:
            errors.add_column(c, justify="left" if c == "subset" else "right")
        for r in rows:
            errors.add_row(*(_fmt(v) for v in r.values()))
        # a log or a pipe gets rich's 80 columns, too narrow for 12 columns of numbers: print those at full width
        width = console.width
        if not console.is_terminal:
            console.width = max(width, LOG_WIDTH)
        try:
            console.print(errors)
        finally:
            console.width = width


def headline(summary: dict[str, Any]) -> dict[str, Any]:
    """The few diagnostics that go into the flat metrics row (metrics.csv, ablation tables)."""
    table = {r["subset"]: r for r in summary.get("depth_errors_m", [])}
    allr, good = table.get("all RoIs", {}), table.get("correct history", {})
    return {
        "proposal_recall": (summary.get("proposals") or {}).get("recall_iou50"),
        "matching_top1": summary.get("matching_top1_accuracy"),
        "median_depth_err_mono": allr.get("median mono"),
        "median_depth_err_fused": allr.get("median fused"),
        "median_depth_err_final": allr.get("median final"),
        "median_depth_err_mono_correct_history": good.get("median mono"),
        "median_depth_err_stereo_correct_history": good.get("median stereo"),
        # every right match (top-1 on its own object), the mono prior counted where the branch declined the sweep
        "median_depth_err_branch_right_match": (summary.get("branch") or {}).get(
            "median_depth_err_branch_correct_match"
        ),
        "median_depth_err_mono_right_match": (summary.get("branch") or {}).get("median_depth_err_mono_correct_match"),
        "mean_depth_err_mono": allr.get("mean mono"),
        "mean_depth_err_stereo_correct_history": good.get("mean stereo"),
        "mAOE_mod_pi": summary.get("mAOE_mod_pi"),
        "median_vel_err_moving": (summary.get("velocity") or {}).get("median_err_predicted_moving"),
        "roi_heading_front_back": (summary.get("roi_heading") or {}).get("front_back_accuracy"),
    }
