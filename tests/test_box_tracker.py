"""The tracker velocity (ours, `eval.box_velocity = tracker`): a moving object's velocity comes from its track in the
global frame, written back in the ego frame; a static object, a new track and a low-score box keep the head's."""

import numpy as np

from smv2d.data.sample import Detections, Frame
from smv2d.engine.box_tracker import TrackerSettings, track_box_velocities

DT = 0.5


def pose(t: float) -> np.ndarray:
    """The ego drives at 5 m/s while turning at 0.1 rad/s."""
    yaw = 0.1 * t
    m = np.eye(4)
    m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    m[:2, 3] = [5.0 * t, 0.0]
    return m


def scene(name: str, frames: int, rng, noise: float = 0.3, score: float = 0.9):
    """A car at 8 m/s along y, a pedestrian at (1, 1) m/s, a static barrier: noisy centres in the ego frame, the
    head's velocity 0 (the level mAVE sits at)."""
    starts = np.array([[10.0, -20.0], [5.0, 5.0], [20.0, 3.0]])
    velocities = np.array([[0.0, 8.0], [1.0, 1.0], [0.0, 0.0]])
    items = []
    for k in range(frames):
        t = k * DT
        m = pose(t)
        world = starts + velocities * t + rng.normal(0, noise, (3, 2))
        ego = (np.c_[world, np.zeros(3)] - m[:3, 3]) @ m[:3, :3]  # global -> ego
        det = Detections(ego, np.ones((3, 3)), np.zeros(3), np.zeros((3, 2)), np.full(3, score), np.array([0, 7, 9]))
        items.append((Frame(f"{name}-{k}", name, t, m, []), det))
    return items, velocities


def global_velocity(frame: Frame, v_ego: np.ndarray) -> np.ndarray:
    return (np.c_[v_ego, np.zeros(len(v_ego))] @ frame.ego_to_global[:3, :3].T)[:, :2]


def test_moving_objects_get_their_tracks_velocity_and_static_ones_keep_the_heads():
    rng = np.random.default_rng(0)
    items, truth = scene("a", 12, rng)
    out = track_box_velocities(items, TrackerSettings(noise=0.3))  # the filter told the centres' noise
    assert len(out) == len(items) and [f.token for f, _ in out] == [f.token for f, _ in items]
    assert all(np.array_equal(d.velocities, np.zeros((3, 2))) for _, d in out[:2])  # under min_hits: the head's
    errors = np.array([np.linalg.norm(global_velocity(f, d.velocities) - truth, axis=1) for f, d in out[6:]])
    assert errors[:, 0].mean() < 1.0 and errors[:, 1].mean() < 0.8  # 8 m/s and 1.4 m/s, from 0.3 m centre noise
    assert (
        np.linalg.norm(np.stack([d.velocities[2] for _, d in out]), axis=1) == 0
    ).mean() >= 0.8  # static: mostly the head's
    head = track_box_velocities(items, TrackerSettings(min_score=0.95))  # every box under the score: the head's
    assert all(np.array_equal(d.velocities, np.zeros((3, 2))) for _, d in head)


def test_a_new_scene_starts_new_tracks():
    rng = np.random.default_rng(1)
    a, _ = scene("a", 6, rng)
    b, _ = scene("b", 3, rng)
    out = track_box_velocities(a + b, TrackerSettings(noise=0.3))
    assert not np.array_equal(out[len(a) - 1][1].velocities, np.zeros((3, 2)))  # scene a's last frame: tracked
    assert np.array_equal(out[len(a)][1].velocities, np.zeros((3, 2)))  # scene b's first frame: no track yet
