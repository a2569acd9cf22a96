"""What two frames can tell about depth without velocities (ours; a bound for the temporal-stereo diagnostics).

Temporal stereo assumes a static world: eq. 14 warps a depth hypothesis of the current frame into the previous
one with the ego motion alone. For an object that moves, the previous view sees it elsewhere, and the hypothesis
that best explains that view is a wrong depth. This module computes, from the ground truth alone, the depth an
ideal sweep would pick: exact object centres in both frames (a perfect match and a perfect matching cost), every
depth along the current ray tried, the one whose direction from the previous camera is closest to the object's
true previous direction. Static objects get their true depth (the test checks it); a moving object gets the depth
its motion fakes, whatever the network. Comparing a model's stereo depth of moving objects with this bound says
whether its error is the method's (two frames, no velocity) or the network's.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
import pandas as pd

from smv2d.geometry import invert_se3, transform_points
from smv2d.model.supervision import identity_hash

DEPTHS = np.geomspace(0.5, 150.0, 2400)
"""Depth hypotheses (m) of the ideal sweep: 0.24 % apart, so the grid adds about 0.1 % of depth error."""


def static_world_depth(
    origin: np.ndarray,
    axis: np.ndarray,
    target: np.ndarray,
    previous_origin: np.ndarray,
    previous_target: np.ndarray,
    depths: np.ndarray = DEPTHS,
) -> np.ndarray:
    """(N,) the camera depth that an ideal static-world sweep picks.

    origin / previous_origin (N, 3): the camera centre now and one frame before, target / previous_target (N, 3):
    the object's centre now and one frame before, axis (N, 3): the current camera's optical axis, all in one frame.
    Each hypothesis is the point at camera depth d on the ray through the current centre; the sweep keeps the one
    seen from the previous camera in the direction closest to the object's previous centre."""
    ray = target - origin
    ray = ray / (ray * axis).sum(-1, keepdims=True)  # unit camera depth along the ray
    points = origin[:, None] + depths[None, :, None] * ray[:, None]  # (N, D, 3)
    seen = points - previous_origin[:, None]
    seen /= np.linalg.norm(seen, axis=-1, keepdims=True)
    truth = previous_target - previous_origin
    truth /= np.linalg.norm(truth, axis=-1, keepdims=True)
    return depths[np.argmax((seen * truth[:, None]).sum(-1), axis=1)]


def _boxes(dataset, index: int) -> tuple[Any, dict[int, np.ndarray]]:
    key = dataset.entries[index][1]
    frame = dataset.frame(key)
    gt = dataset.ground_truth(key, frame)
    return frame, {identity_hash(t): c for t, c in zip(gt.instance_ids, np.asarray(gt.centers))}


def add_two_view_depth(diagnostics: pd.DataFrame, dataset) -> pd.DataFrame:
    """The diagnostics' RoIs with a history (one row each, ``smv2d eval``'s diagnostics.csv), plus
    ``depth_two_view``: the ideal static-world sweep's depth of their GT object (NaN where the object is not in
    the previous frame's annotations), and ``motion_along_baseline``: |cos| of the angle between the object's
    velocity and the ego's displacement (NaN for objects at rest)."""
    out = diagnostics[diagnostics["history"].astype(str) == "True"].copy()
    out["depth_two_view"] = np.nan
    out["motion_along_baseline"] = np.nan
    boxes = cache(lambda i: _boxes(dataset, i))  # each frame's GT is read once, as "now" and as "before"

    for sample, rows in out.groupby("sample"):
        sample = int(sample)
        if dataset.index_in_scene(sample) == 0:
            continue
        (frame, now), (before, then) = boxes(sample), boxes(sample - 1)
        previous_to_current = invert_se3(frame.ego_to_global) @ before.ego_to_global
        baseline = previous_to_current[:3, 3]
        picked, args = [], []
        for index, row in rows.iterrows():
            identity, view = int(row["identity"]), int(row["camera"])
            if identity not in now or identity not in then:
                continue
            cam_now = frame.cameras[view].cam_to_ego
            cam_before = previous_to_current @ before.cameras[view].cam_to_ego
            args.append(
                (
                    cam_now[:3, 3],
                    cam_now[:3, 2],
                    now[identity],
                    cam_before[:3, 3],
                    transform_points(previous_to_current, then[identity][None])[0],
                )
            )
            picked.append(index)
        if not picked:
            continue
        origin, axis, target, previous_origin, previous_target = (np.stack(a) for a in zip(*args))
        out.loc[picked, "depth_two_view"] = static_world_depth(origin, axis, target, previous_origin, previous_target)
        moved = (target - previous_target)[:, :2]
        distance = np.linalg.norm(moved, axis=1)
        cosine = np.abs(moved @ baseline[:2]) / np.maximum(distance * np.linalg.norm(baseline[:2]), 1e-9)
        out.loc[picked, "motion_along_baseline"] = np.where(distance > 0.05, cosine, np.nan)
    return out
