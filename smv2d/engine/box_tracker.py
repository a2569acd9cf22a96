"""Ours (inference; `eval.box_velocity = tracker`): the boxes' velocity from a tracker over the detections, as
AB3DMOT / CenterPoint's tracking estimate it, instead of the velocity head's regression (the paper's).

Per scene, in time order, per class: every box at or above ``min_score`` is associated with the tracks' predicted
positions (global frame, so the ego motion is out of them) by scipy's Hungarian assignment on the Mahalanobis
distance of its centre under the track's innovation covariance, gated at the ``gate`` quantile of chi2_2 (a new track's
velocity is unknown, so its gate is wide: a car at 10 m/s moves 5 m between nuScenes keyframes); each track is a constant-velocity Kalman filter (filterpy) whose measurement noise is ``noise`` m and
process noise a white acceleration of ``accel`` m/s^2; an unmatched box starts a track, a track unmatched for more
than ``max_age`` frames ends. A box takes its track's velocity where the filter's 95 % ellipse excludes zero
(v' P_v^-1 v > chi2_2(0.95)) and keeps the head's elsewhere (new tracks, static objects, boxes under ``min_score``).
Measured against the head and the two-frame displacement in reports/velocity_bound.md and
docs/experiments/motion.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from smv2d.data.sample import Detections, Frame

SIGNIFICANT = float(chi2.ppf(0.95, 2))
"""A track's velocity counts as motion where v' P_v^-1 v exceeds this: its 95 % ellipse excludes zero."""


@dataclass(frozen=True)
class TrackerSettings:
    """The defaults were chosen by the devkit's mAVE on the demo checkpoint's `synth_train` evaluation
    (reports/tracker_settings_train.md), not on the split they are reported on."""

    min_score: float = 0.3
    gate: float = 0.99
    noise: float = 1.0
    accel: float = 1.0
    max_age: int = 2
    init_speed_sd: float = 3.0
    """The standard deviation (m/s) of a new track's unknown velocity, per axis: it sets the gate of its second box."""
    min_hits: int = 3
    """A track's velocity is used from its ``min_hits``-th box on."""


class Track:
    """One object's constant-velocity Kalman filter in the global frame (also scripts/velocity_bound.py's)."""

    def __init__(self, xy: np.ndarray, t: float, noise: float, speed_sd: float):
        self.kf = KalmanFilter(dim_x=4, dim_z=2)  # state (x, vx, y, vy), global frame
        self.kf.x = np.array([xy[0], 0.0, xy[1], 0.0])
        self.kf.H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        self.kf.R = np.eye(2) * noise**2
        self.kf.P = np.diag([noise**2, speed_sd**2, noise**2, speed_sd**2])  # the velocity unknown until a second box
        self.t, self.hits, self.missed = t, 1, 0

    def predict(self, t: float, accel: float) -> np.ndarray:
        dt = t - self.t
        self.kf.F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]], dtype=float)
        self.kf.Q = Q_discrete_white_noise(dim=2, dt=max(dt, 1e-3), var=accel**2, block_size=2)
        self.kf.predict()
        self.t = t
        return self.kf.x[[0, 2]]

    def distances(self, xy: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distances of centres (K, 2) from the predicted position."""
        kf = self.kf
        innovation = xy - kf.x[[0, 2]]
        cov = kf.H @ kf.P @ kf.H.T + kf.R
        return np.einsum("ki,ij,kj->k", innovation, np.linalg.inv(cov), innovation)

    def velocity(self, min_hits: int) -> np.ndarray | None:
        """The filter's velocity where it is significant (and the track has ``min_hits`` boxes), else None."""
        v = self.kf.x[[1, 3]]
        cov = self.kf.P[np.ix_([1, 3], [1, 3])]
        return v.copy() if self.hits >= min_hits and v @ np.linalg.solve(cov, v) > SIGNIFICANT else None


def track_box_velocities(items: list[tuple[Frame, Detections]], settings: TrackerSettings) -> list[tuple]:
    """``items`` (frame, detections in its ego frame), scene by scene in time order, with each box's velocity from
    its track where the track's is significant, else the box's own (the head's)."""
    out = []
    gate = float(chi2.ppf(settings.gate, 2))
    tracks: dict[int, list[Track]] = {}
    scene = None
    for frame, det in items:
        if frame.scene != scene:
            scene, tracks = frame.scene, {}
        rotation, translation = frame.ego_to_global[:3, :3], frame.ego_to_global[:3, 3]
        centres = (det.centers @ rotation.T + translation)[:, :2]
        velocities = det.velocities.copy()
        for label in np.unique(det.labels):
            boxes = np.flatnonzero((det.labels == label) & (det.scores >= settings.min_score))
            live = tracks.setdefault(int(label), [])
            for tr in live:
                tr.predict(frame.timestamp, settings.accel)
            cost = np.stack([tr.distances(centres[boxes]) for tr in live], 1) if live else np.zeros((len(boxes), 0))
            rows, cols = linear_sum_assignment(np.where(cost > gate, 1e6, cost))
            pairs = [(r, c) for r, c in zip(rows, cols) if cost[r, c] <= gate]
            matched_tracks = {c for _, c in pairs}
            for r, c in pairs:
                track = live[c]
                track.kf.update(centres[boxes[r]])
                track.hits, track.missed = track.hits + 1, 0
                v = track.velocity(settings.min_hits)
                if v is not None:  # global -> ego axes (the box's velocity is written in its ego frame)
                    velocities[boxes[r]] = (rotation.T @ np.array([v[0], v[1], 0.0]))[:2]
            for c, track in enumerate(live):
                if c not in matched_tracks:
                    track.missed += 1
            started = [Track(centres[b], frame.timestamp, settings.noise, settings.init_speed_sd) for k, b in enumerate(boxes)
                       if k not in {r for r, _ in pairs}]  # fmt: skip
            tracks[int(label)] = [tr for tr in live if tr.missed <= settings.max_age] + started
        out.append((frame, dataclasses.replace(det, velocities=velocities)))
    return out
