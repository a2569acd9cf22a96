"""What a moving classifier could tell from one frame at best (ours; docs/experiments/motion.md, "Which objects
move"): on the default synthetic world's objects (exact GT, within 50 m of the ego, every keyframe they are alive), a histogram classifier
over (class, lateral offset in the ego frame in 0.75 m bins, facing with or against the ego) fit on the training
scenes, its AUC for "moving" on the validation scenes, with Gaussian noise added to the lateral offset (the mono
prior's error). No model, no network: `simulate_scene` only.

    python scripts/moving_cue_ceiling.py
"""

from __future__ import annotations

import numpy as np

from smv2d.data.default_world import DEFAULT_WORLD
from smv2d.data.synth.generate import scene_splits
from smv2d.data.synth.world import simulate_scene
from smv2d.engine.diagnostics import auc

RANGE_M, BIN_M = 50.0, 0.75


def objects(cfg=DEFAULT_WORLD) -> np.ndarray:
    """(N, 5): scene, class index, lateral offset y (m, ego frame), cos(heading - ego heading), moving; one row per
    object and keyframe it is alive within RANGE_M of the ego."""
    rows = []
    for k in range(cfg.scenes):
        scene = simulate_scene(cfg, k)
        for f in range(scene.num_frames):
            ego = scene.ego_to_world[f]
            world_to_ego, ego_yaw = np.linalg.inv(ego), np.arctan2(ego[1, 0], ego[0, 0])
            for o in scene.objects:
                p = world_to_ego @ np.r_[o.centers[f], 1.0]
                if o.alive[f] and np.hypot(p[0], p[1]) <= RANGE_M:
                    rows.append((k, o.class_index, p[1], np.cos(o.yaws[f] - ego_yaw), o.moving))
    return np.array(rows, dtype=float)


def ceiling_auc(rows: np.ndarray, val: np.ndarray, lateral_noise: float) -> float:
    """AUC on the validation rows of P(moving | class, lateral bin, facing), counted on the training rows (add-one
    smoothing towards the training rate)."""
    scene, cls, y, facing, moving = rows.T
    y = y + np.random.default_rng(0).normal(0, lateral_noise, len(y))
    keys = [tuple(k) for k in np.stack([cls, np.clip(np.round(y / BIN_M), -20, 20), np.sign(facing)], 1)]
    counts: dict[tuple, list[float]] = {}
    for key, m, v in zip(keys, moving, val):
        if not v:
            c = counts.setdefault(key, [0.0, 0.0])
            c[0] += m
            c[1] += 1
    rate = moving[~val].mean()
    score = np.array([(counts[k][0] + rate) / (counts[k][1] + 1) if k in counts else rate for k in keys])
    return auc(score[val], moving[val].astype(bool))


def main() -> None:
    rows = objects()
    splits = scene_splits(DEFAULT_WORLD)
    val = np.array([splits[int(k)] == "val" for k in rows[:, 0]])
    print(
        f"default world, {int(val.sum())} validation object-frames within {RANGE_M:.0f} m, "
        f"moving fraction {rows[val, 4].mean():.2f}"
    )
    for noise in (0.0, 0.5, 1.0, 2.0):
        print(f"lateral noise {noise} m: AUC {ceiling_auc(rows, val, noise):.3f}")


if __name__ == "__main__":
    main()
