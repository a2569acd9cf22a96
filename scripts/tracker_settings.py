"""The tracker velocity's settings against the devkit's mAVE / mAAE / NDS (ours; issue 43): one `smv2d eval` folder's
boxes (its results_nusc.json, head velocities) re-tracked with each setting of `smv2d.engine.box_tracker` and scored
by the devkit. Choose on the training split's evaluation (`smv2d eval --split synth_train`), report on the
validation split's once: the settings are then not fitted to the numbers they are judged on.

    python scripts/tracker_settings.py --eval work_dirs/synth-cpu-stereo/eval_synth_train --out tracker_settings
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smv2d.data.classes import CLASS_INDEX, CLASS_NAMES, attribute_for  # noqa: E402
from smv2d.data.nuscenes_dataset import evaluate_nuscenes  # noqa: E402
from smv2d.data.sample import Detections, Frame  # noqa: E402
from smv2d.engine.box_tracker import TrackerSettings, track_box_velocities  # noqa: E402
from smv2d.engine.checkpoint import git_commit  # noqa: E402
from smv2d.report.script_report import write_script_report  # noqa: E402


def frames_of(results: dict, nusc) -> list[tuple[Frame, Detections, list[dict]]]:
    """The results' boxes as the tracker's input, scene by scene in time order: global coordinates, so each
    frame's ego pose is the identity."""
    out = []
    for token, boxes in results.items():
        sample = nusc.get("sample", token)
        det = Detections(
            np.array([b["translation"] for b in boxes]).reshape(-1, 3),
            np.zeros((len(boxes), 3)),
            np.zeros(len(boxes)),
            np.array([b["velocity"] for b in boxes], dtype=float).reshape(-1, 2),
            np.array([b["detection_score"] for b in boxes]),
            np.array([CLASS_INDEX[b["detection_name"]] for b in boxes], dtype=int),
        )
        out.append((Frame(token, sample["scene_token"], sample["timestamp"] / 1e6, np.eye(4), []), det, boxes))
    return sorted(out, key=lambda x: (x[0].scene, x[0].timestamp))


def score(frames, settings: TrackerSettings | None, nusc, split: str, meta: dict) -> dict:
    items = [(f, d) for f, d, _ in frames]
    tracked = track_box_velocities(items, settings) if settings else items
    results = {}
    for (frame, det), (_, _, boxes) in zip(tracked, frames):
        results[frame.token] = [
            {**b, "velocity": [float(v[0]), float(v[1])],
             "attribute_name": attribute_for(CLASS_NAMES[label], float(np.hypot(*v)))}
            for b, v, label in zip(boxes, det.velocities, det.labels)
        ]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "results_nusc.json"
        path.write_text(json.dumps({"meta": meta, "results": results}))
        summary = evaluate_nuscenes(path, nusc, split, Path(tmp) / "eval")
    return {
        "mAVE": summary["tp_errors"]["vel_err"],
        "mAAE": summary["tp_errors"]["attr_err"],
        "NDS": summary["nd_score"],
    }


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--eval", type=Path, required=True, help="an `smv2d eval` folder (results_nusc.json, metrics.csv)")
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--min-score", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.3])
    ap.add_argument("--gate", type=float, nargs="+", default=[0.9, 0.99])
    ap.add_argument("--noise", type=float, nargs="+", default=[1.0])
    ap.add_argument("--accel", type=float, nargs="+", default=[0.5, 2.0])
    ap.add_argument("--init-speed-sd", type=float, nargs="+", default=[3.0, 10.0])
    ap.add_argument("--min-hits", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--out", default="tracker_settings")
    ap.add_argument("--report-dir", type=Path, default=Path("reports"))
    args = ap.parse_args(argv)
    from nuscenes import NuScenes

    prov = pd.read_csv(args.eval / "metrics.csv").iloc[0].to_dict()
    dataroot = re.search(r"\((.*)\)", str(prov["dataset"])).group(1)
    nusc = NuScenes(version=args.version, dataroot=dataroot, verbose=False)
    raw = json.loads((args.eval / "results_nusc.json").read_text())
    frames = frames_of(raw["results"], nusc)
    rows = [{"velocity": "head", **score(frames, None, nusc, prov["split"], raw["meta"])}]
    zero = [(f, dataclasses.replace(d, velocities=np.zeros_like(d.velocities)), b) for f, d, b in frames]
    rows.append({"velocity": "zero", **score(zero, None, nusc, prov["split"], raw["meta"])})
    grid = itertools.product(args.min_score, args.gate, args.noise, args.accel, args.init_speed_sd, args.min_hits)
    for min_score, gate, noise, accel, speed_sd, hits in grid:
        settings = dataclasses.replace(
            TrackerSettings(), min_score=min_score, gate=gate, noise=noise, accel=accel, init_speed_sd=speed_sd,
            min_hits=hits,
        )  # fmt: skip
        rows.append(
            {
                "velocity": "tracker",
                **dataclasses.asdict(settings),
                **score(frames, settings, nusc, prov["split"], raw["meta"]),
            }
        )
        print(rows[-1], flush=True)
    table = pd.DataFrame(rows).round(4)
    write_script_report(
        args.out,
        "The tracker velocity's settings (devkit mAVE / mAAE / NDS on one evaluation's boxes)",
        "The same boxes each time (their positions, sizes, classes and scores as the checkpoint predicted them); only "
        "their velocities differ (and the attribute, which follows the speed). `head`: the velocity head's; `zero`: "
        "none; `tracker`: smv2d/engine/box_tracker.py with the settings of the row.",
        f"Dataset {prov.get('dataset')}, split {prov.get('split')}; checkpoint {prov.get('checkpoint')} (preset "
        f"{prov.get('preset')}, detector {prov.get('detector')}, trained at {prov.get('trained_at_commit')}), "
        f"evaluated at {prov.get('commit')} ({args.eval})",
        table,
        "tracker_settings.py",
        argv,
        commit=git_commit(),
        report_dir=args.report_dir,
    )
    print((args.report_dir / f"{args.out}.md").read_text())


if __name__ == "__main__":
    main(sys.argv[1:])
