"""How exact a velocity the boxes' own track gives (ours; issue 43, item 1): the velocity of each box an `smv2d eval`
wrote, against the GT's, estimated four ways on the same boxes: zero (the level mAVE sits at today), the velocity
head's regression (the box's own), the two-frame displacement of the box's centre (centre_t minus centre_t-1 over
dt, as the association hands it to the model), and a constant-velocity Kalman filter (filterpy, AB3DMOT's step; smv2d.engine.box_tracker.Track) over
the whole track of the box's centres up to t. Boxes are matched to GT boxes per sample as the devkit's TP matching at
2 m does (per class, greedily by score); the track of a box is its GT instance's (association by GT identity: an
upper bound on the model's own matching). Centres are global (the ego motion is out of them); the filter's
measurement noise is the matched centres' own RMS error (not tuned on the velocities), its process noise a white
acceleration of --accel m/s^2 (each value is a row); the gated rows take the filter's velocity where its 95 %
ellipse excludes zero and the head's elsewhere (no threshold fitted to the GT).

    python scripts/velocity_bound.py --eval work_dirs/synth-cpu-stereo/eval_synth_val --out velocity_bound
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smv2d.engine.box_tracker import Track  # noqa: E402
from smv2d.engine.checkpoint import git_commit  # noqa: E402
from smv2d.model.moving_head import MOVING_SPEED  # noqa: E402
from smv2d.report.script_report import write_script_report  # noqa: E402

MATCH_DISTANCE = 2.0
"""Centre distance (m) of a TP, the devkit's middle threshold and the one its TP errors (mAVE) are computed at."""


def ground_truth(dataroot: str, version: str, samples: set[str]) -> pd.DataFrame:
    """One row per evaluable GT box of the given samples: its sample, scene, time, instance, class, centre and
    velocity (the devkit's ``box_velocity``, which its evaluator uses too)."""
    from nuscenes import NuScenes
    from nuscenes.eval.detection.utils import category_to_detection_name

    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    rows = []
    for token in samples:
        sample = nusc.get("sample", token)
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:  # the devkit's filter
                continue
            v = nusc.box_velocity(ann_token)[:2]
            rows.append(
                dict(
                    sample=token,
                    scene=sample["scene_token"],
                    t=sample["timestamp"] / 1e6,
                    instance=ann["instance_token"],
                    name=name,
                    x=ann["translation"][0],
                    y=ann["translation"][1],
                    gt_vx=v[0],
                    gt_vy=v[1],
                )
            )
    return pd.DataFrame(rows)


def match(results: dict, gt: pd.DataFrame) -> pd.DataFrame:
    """Each GT box with the box matched to it (per class, greedily by score, centre within MATCH_DISTANCE, as the
    devkit's accumulate): the box's centre, score and velocity; unmatched GT boxes are left out."""
    out = []
    for token, boxes in results.items():
        g = gt[gt["sample"] == token]
        for name, gc in g.groupby("name"):
            preds = sorted((b for b in boxes if b["detection_name"] == name), key=lambda b: -b["detection_score"])
            centres = gc[["x", "y"]].to_numpy()
            free = np.ones(len(gc), dtype=bool)
            for b in preds:
                if not free.any():
                    break
                d = np.linalg.norm(centres - np.asarray(b["translation"][:2]), axis=1)
                d[~free] = np.inf
                k = int(np.argmin(d))
                if d[k] < MATCH_DISTANCE:
                    free[k] = False
                    out.append(
                        {
                            **gc.iloc[k].to_dict(),
                            "px": b["translation"][0],
                            "py": b["translation"][1],
                            "head_vx": b["velocity"][0],
                            "head_vy": b["velocity"][1],
                            "score": b["detection_score"],
                        }
                    )
    return pd.DataFrame(out)


def track_velocities(tracks: pd.DataFrame, frame_dt: float, noise: float, accel: float) -> pd.DataFrame:
    """Per matched box (sorted by instance and time): the two-frame velocity (where the instance was matched in the
    scene's previous sample too) and the Kalman velocity after the update at that box (from the track's second
    box on), the filter predicting through samples where the instance was not matched."""
    two = np.full((len(tracks), 2), np.nan)
    kalman = np.full((len(tracks), 2), np.nan)
    significant = np.zeros(len(tracks), dtype=bool)
    for _, idx in tracks.groupby("instance").indices.items():
        idx = idx[np.argsort(tracks["t"].to_numpy()[idx])]
        t, xy = tracks["t"].to_numpy()[idx], tracks[["px", "py"]].to_numpy()[idx]
        track = None
        for j, i in enumerate(idx):
            if j > 0 and t[j] - t[j - 1] < 1.5 * frame_dt:
                two[i] = (xy[j] - xy[j - 1]) / (t[j] - t[j - 1])
            if track is None:
                track = Track(xy[j], t[j], noise, speed_sd=10.0)
                continue
            track.predict(t[j], accel)
            track.kf.update(xy[j])
            track.hits += 1
            kalman[i] = track.kf.x[[1, 3]]
            significant[i] = track.velocity(min_hits=2) is not None
    out = tracks.copy()
    out[["two_vx", "two_vy"]] = two
    out[["kf_vx", "kf_vy"]] = kalman
    out["kf_significant"] = significant
    return out


def errors(df: pd.DataFrame, accels: list[float]) -> pd.DataFrame:
    """Mean and median |v - v_GT| (m/s) of each estimator on the boxes where all are defined, static and moving."""
    gt = df[["gt_vx", "gt_vy"]].to_numpy()
    speed = np.linalg.norm(gt, axis=1)
    estimators = {
        "zero velocity": np.zeros_like(gt),
        "velocity head (the box's)": df[["head_vx", "head_vy"]].to_numpy(),
    }
    estimators["two-frame displacement"] = df[["two_vx", "two_vy"]].to_numpy(float)
    for a in accels:
        kf = df[[f"kf{a:g}_vx", f"kf{a:g}_vy"]].to_numpy(float)
        estimators[f"Kalman filter, accel {a:g} m/s^2"] = kf
        moving = df[f"kf{a:g}_significant"].to_numpy(bool)[:, None]
        gated = np.where(moving, kf, df[["head_vx", "head_vy"]].to_numpy(float))
        estimators[f"Kalman filter where significant (95 %), else the head; accel {a:g}"] = gated
    defined = np.all([np.isfinite(v).all(1) for v in estimators.values()], axis=0)
    rows = []
    for part, mask in (("static", speed <= MOVING_SPEED), ("moving", speed > MOVING_SPEED), ("all", speed >= 0)):
        m = mask & defined
        for name, v in estimators.items():
            err = np.linalg.norm(v[m] - gt[m], axis=1)
            rows.append(
                {
                    "estimator": name,
                    "GT objects": part,
                    "boxes": int(m.sum()),
                    "mean GT speed (m/s)": float(speed[m].mean()) if m.any() else None,
                    "mean error (m/s)": float(err.mean()) if m.any() else None,
                    "median error (m/s)": float(np.median(err)) if m.any() else None,
                }
            )
    frame = pd.DataFrame(rows)
    zero = frame[frame["estimator"] == "zero velocity"].set_index("GT objects")["mean error (m/s)"]
    reference = frame["GT objects"].map(zero)
    frame["mean error / zero velocity's"] = (frame["mean error (m/s)"] / reference).where(reference > 0)
    return frame.round(3)


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--eval", type=Path, required=True, help="an `smv2d eval` folder (results_nusc.json, metrics.csv)")
    ap.add_argument("--dataroot", help="the dataset root (default: the one metrics.csv names)")
    ap.add_argument("--version", default="v1.0-synth", help="nuScenes version folder")
    ap.add_argument("--accel", type=float, action="append", help="process noise of the filter (m/s^2), repeatable")
    ap.add_argument("--out", default="velocity_bound")
    ap.add_argument("--report-dir", type=Path, default=Path("reports"))
    args = ap.parse_args(argv)
    accels = args.accel or [0.5, 2.0]
    results_path, csv = args.eval / "results_nusc.json", args.eval / "metrics.csv"
    for path in (results_path, csv):
        if not path.is_file():
            raise SystemExit(f"{path}: no such file (run `smv2d eval` into {args.eval} first)")
    prov = pd.read_csv(csv).iloc[0].to_dict()
    dataroot = args.dataroot or re.search(r"\((.*)\)", str(prov.get("dataset", ""))).group(1)
    results = json.loads(results_path.read_text())["results"]
    gt = ground_truth(dataroot, args.version, set(results))
    matched = match(results, gt)
    centre_rms = float(
        np.sqrt(((matched[["px", "py"]].to_numpy() - matched[["x", "y"]].to_numpy()) ** 2).sum(1).mean())
    )
    frame_dt = float(np.median(np.diff(np.sort(gt.drop_duplicates("sample")["t"].to_numpy()))))
    df = None
    for a in accels:
        tv = track_velocities(matched, frame_dt, centre_rms, a)
        named = {"kf_vx": f"kf{a:g}_vx", "kf_vy": f"kf{a:g}_vy", "kf_significant": f"kf{a:g}_significant"}
        if df is None:
            df = tv.rename(columns=named)
        else:
            df[list(named.values())] = tv[list(named)].to_numpy()
    table = errors(df, accels)
    provenance = (
        f"Dataset {prov.get('dataset')}, split {prov.get('split')}; checkpoint {prov.get('checkpoint')} (preset "
        f"{prov.get('preset')}, detector {prov.get('detector')}, trained at {prov.get('trained_at_commit')}), evaluated "
        f"at {prov.get('commit')} ({args.eval}); {len(gt)} evaluable GT boxes, {len(matched)} matched at "
        f"{MATCH_DISTANCE:g} m; matched centres' RMS error {centre_rms:.3f} m (the filter's measurement noise); "
        f"frames {frame_dt:g} s apart; moving = GT speed > {MOVING_SPEED:g} m/s"
    )
    write_script_report(
        args.out,
        "Velocity from the boxes' own track: two-frame and filtered, against the head",
        "Every estimator on the same matched boxes (those whose instance was matched in the previous sample too); "
        "the track is the GT instance's (association by GT identity), the centres the model's boxes. "
        "`mean error / zero velocity's` < 1: better than predicting no motion (mAVE's reference).",
        provenance,
        table,
        "velocity_bound.py",
        argv,
        commit=git_commit(),
        report_dir=args.report_dir,
    )
    print((args.report_dir / f"{args.out}.md").read_text())


if __name__ == "__main__":
    main(sys.argv[1:])
