"""Scene simulation of the synthetic world: an ego vehicle driving, objects of all 10 classes
(moving and parked, entering and leaving view, some appearing mid-scene), static occluders and a
tilted ground plane. Everything is drawn from one numpy Generator, so a seed fixes the world."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from smv2d.config.schema import MAX_EGO_SPEED, MAX_OCCLUDERS
from smv2d.data.classes import CLASSES
from smv2d.geometry import rot_z, se3

GENERATOR_VERSION = "3"
"""Bump when the generator's output changes: the embedded default world is regenerated."""


ORIENTATION_CUES = ("faces", "two-tone")
"""Values of WorldConfig.orientation_cues."""
ADDED_KNOBS = {"orientation_cues": "faces"}
"""WorldConfig fields added after generator version 3, with the value that renders what version 3 rendered: at
that value they stay out of a world's identity (its cache folder, a run's config key), so adding a knob does not
regenerate or re-key the worlds and runs that do not use it."""


def world_identity(cfg: "WorldConfig") -> dict:
    """What identifies a generated world: every field, except those of ADDED_KNOBS at their version-3 value."""
    import dataclasses

    return {k: v for k, v in dataclasses.asdict(cfg).items() if not (k in ADDED_KNOBS and v == ADDED_KNOBS[k])}


MAX_OBJECTS = 400
"""The most annotated objects per synthetic scene (nuScenes keyframes hold up to a few hundred boxes)."""


@dataclass(frozen=True)
class WorldConfig:
    """Knobs of the synthetic world. Defaults give a nuScenes-like urban street."""

    scenes: int = 10
    """Number of scenes (logs)."""
    frames: int = 20
    """Annotated frames per scene (nuScenes keyframes at 2 Hz; AV2 sweeps at 10 Hz)."""
    seed: int = 0
    """Random seed: the same seed gives byte-identical tables and images."""
    image_size: tuple[int, int] = (800, 450)
    """Rendered image size (width, height) of the landscape cameras (AV2's front-centre camera is portrait)."""
    val_fraction: float = 0.25
    """Fraction of scenes in the validation split (at least one scene each)."""
    ego_speed: float = 8.0
    """Mean ego speed (m/s): with the frame interval, the temporal-stereo baseline (4 m at 2 Hz)."""
    ego_speed_spread: float = 0.5
    """Per-scene ego speed is drawn uniformly from ego_speed * [1 - spread, 1 + spread]."""
    ego_max_yaw_rate: float = 0.12
    """Largest per-scene turning rate of the ego (rad/s), drawn uniformly in [-max, max]."""
    objects_per_scene: int = 40
    """Annotated objects placed along each scene's route (the first ten are one of each class)."""
    moving_fraction: float = 0.5
    """Probability that an object of a class that can move is moving."""
    size_spread: float = 0.1
    """Relative standard deviation of each object dimension around its class's typical size."""
    ground_grade: float = 0.03
    """Largest slope of the ground plane in x and y (rise over run): objects sit at varying heights."""
    new_object_rate: float = 0.15
    """Fraction of objects that appear mid-scene (no previous frame to match: what the gate handles)."""
    occluders_per_scene: int = 8
    """Static unannotated structures (walls, kiosks, pillars) beside the road that occlude objects."""
    frame_interval: float = 0.5
    """Seconds between annotated frames (set by the output format: 0.5 nuScenes, 0.1 AV2)."""
    orientation_cues: str = "faces"
    """What shows an object's heading: `faces` (generator version 3: marked front and back faces, seen only when
    the front or back is in view) or `two-tone` (ours: also the front half of every vehicle, cycle and pedestrian
    lighter and the back half darker, so the heading shows from the side too)."""

    def __post_init__(self):
        from smv2d.errors import ConfigError

        w, h = self.image_size
        checks = [
            (self.scenes >= 2, "scenes", "must be >= 2 (one train and one val scene)"),
            (self.frames >= 2, "frames", "must be >= 2 (temporal stereo needs a previous frame)"),
            (w >= 32 and h >= 32, "image_size", "width and height must be >= 32"),
            (0.0 < self.val_fraction < 1.0, "val_fraction", "must be in (0, 1)"),
            (self.seed >= 0, "seed", "must be >= 0"),
            (0.0 <= self.ego_speed <= MAX_EGO_SPEED, "ego_speed", f"must be in [0, {MAX_EGO_SPEED:g}] m/s"),
            (0.0 <= self.ego_speed_spread <= 1.0, "ego_speed_spread", "must be in [0, 1]"),
            (0.0 <= self.ego_max_yaw_rate <= 1.0, "ego_max_yaw_rate", "must be in [0, 1] rad/s"),
            (
                len(CLASSES) <= self.objects_per_scene <= MAX_OBJECTS,
                "objects_per_scene",
                f"must be in {len(CLASSES)}..{MAX_OBJECTS} (every class once, at most {MAX_OBJECTS})",
            ),
            (w <= 4096 and h <= 4096, "image_size", "width and height must be <= 4096 (nuScenes' own: 1600x900)"),
            (0.0 <= self.moving_fraction <= 1.0, "moving_fraction", "must be in [0, 1]"),
            (
                self.orientation_cues in ORIENTATION_CUES,
                "orientation_cues",
                f"must be one of {', '.join(ORIENTATION_CUES)}",
            ),
            (0.0 <= self.size_spread <= 0.3, "size_spread", "must be in [0, 0.3]"),
            (0.0 <= self.ground_grade <= 0.2, "ground_grade", "must be in [0, 0.2]"),
            (0.0 <= self.new_object_rate <= 1.0, "new_object_rate", "must be in [0, 1]"),
            (
                0 <= self.occluders_per_scene <= MAX_OCCLUDERS,
                "occluders_per_scene",
                f"must be in 0..{MAX_OCCLUDERS}",
            ),
            (0.0 < self.frame_interval <= 1.0, "frame_interval", "must be in (0, 1] s"),
        ]
        for ok, name, message in checks:
            if not ok:
                raise ConfigError(f"world.{name} = {getattr(self, name)!r}: {message}")


@dataclass
class Part:
    """A box-shaped part of an object, in the object's frame (x along length, y along width, z up)."""

    offset: np.ndarray  # (3,) metres
    extent: np.ndarray  # (3,) full length, width, height in metres


@dataclass
class SimObject:
    index: int
    class_index: int
    size_wlh: np.ndarray  # (3,)
    centers: np.ndarray  # (F, 3) world
    yaws: np.ndarray  # (F,) world
    velocities: np.ndarray  # (F, 2) world, m/s
    alive: np.ndarray  # (F,) bool
    moving: bool
    parts: list[Part]
    color: np.ndarray  # (3,) base colour in [0, 1]
    texture_seed: int
    pattern: str  # texture style of the class
    cues: str = ""  # front / back markings of the class (render.py): vehicle, trailer, cycle, pedestrian or none
    two_tone: bool = False  # front half lighter, back half darker (WorldConfig.orientation_cues = two-tone)

    @property
    def class_name(self) -> str:
        return CLASSES[self.class_index].name


@dataclass
class Occluder:
    center: np.ndarray  # (3,) world
    yaw: float
    extent: np.ndarray  # (3,) length, width, height
    color: np.ndarray
    texture_seed: int


@dataclass
class SceneSim:
    index: int
    name: str
    timestamps_us: np.ndarray  # (F,) int64
    ego_to_world: np.ndarray  # (F, 4, 4)
    ego_speed: float
    ground: np.ndarray  # (3,) plane z = g[0] x + g[1] y + g[2]
    objects: list[SimObject]
    occluders: list[Occluder] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return len(self.timestamps_us)

    def ground_z(self, x, y):
        return self.ground[0] * x + self.ground[1] * y + self.ground[2]


def token(seed: int, *parts) -> str:
    """A deterministic 32-hex-digit token (the nuScenes token shape)."""
    return hashlib.md5("/".join(map(str, (seed, *parts))).encode()).hexdigest()


# Part layouts per class as fractions of (length, width, height): (cx, cy, cz, sl, sw, sh).
_PARTS = {
    "car": [(0, 0, -0.225, 1, 1, 0.55), (-0.05, 0, 0.275, 0.5, 0.88, 0.45)],
    "truck": [(0.37, 0, -0.1, 0.26, 1, 0.8), (-0.13, 0, 0, 0.74, 1, 1)],
    "trailer": [(0, 0, 0.1, 1, 1, 0.8), (-0.3, 0, -0.4, 0.25, 0.9, 0.2), (0.3, 0, -0.4, 0.1, 0.3, 0.2)],
    "bus": [(0, 0, 0, 1, 1, 1)],
    "construction_vehicle": [
        (0.1, 0, -0.2, 0.8, 1, 0.6),
        (-0.25, 0, 0.3, 0.35, 0.7, 0.4),
        (0.45, 0, 0.2, 0.1, 0.3, 0.2),
    ],
    "bicycle": [(0, 0, -0.15, 1, 0.25, 0.7), (0.35, 0, 0.3, 0.1, 1, 0.2)],
    "motorcycle": [(0, 0, -0.15, 1, 0.5, 0.7), (0.1, 0, 0.3, 0.5, 0.6, 0.4)],
    "pedestrian": [(0, 0, -0.29, 0.4, 0.6, 0.42), (0, 0, 0.15, 0.6, 0.9, 0.45), (0, 0, 0.44, 0.4, 0.4, 0.12)],
    "traffic_cone": [(0, 0, -0.45, 1, 1, 0.1), (0, 0, -0.15, 0.6, 0.6, 0.5), (0, 0, 0.3, 0.3, 0.3, 0.4)],
    "barrier": [(0, 0, 0, 1, 1, 1)],
}
_PATTERN = {
    "car": "noise",
    "truck": "panels",
    "trailer": "panels",
    "bus": "windows",
    "construction_vehicle": "noise",
    "bicycle": "noise",
    "motorcycle": "noise",
    "pedestrian": "noise",
    "traffic_cone": "bands",
    "barrier": "stripes",
}
_CUES = {
    "car": "vehicle",
    "truck": "vehicle",
    "bus": "vehicle",
    "construction_vehicle": "vehicle",
    "trailer": "trailer",
    "bicycle": "cycle",
    "motorcycle": "cycle",
    "pedestrian": "pedestrian",
}
"""What tells an object's front from its back (render.py): a light front with head lamps and a windscreen, a red band
across the back (vehicles; a trailer only the red back), a light front and a red back (cycles), a face in front
and hair and a backpack behind (pedestrians). Cones and barriers stay symmetric (nuScenes scores no cone
orientation, barriers modulo pi)."""
_CLASS_WEIGHTS = np.array([0.32, 0.08, 0.04, 0.05, 0.04, 0.06, 0.06, 0.19, 0.08, 0.08])


EGO_LENGTH, EGO_WIDTH = 4.6, 1.9


def _overlap(a, b) -> np.ndarray:
    """Per frame, whether two rectangles (centres (F, 2), yaws (F,), length, width) overlap (separating axes)."""
    (ca, ya, la, wa), (cb, yb, lb, wb) = a, b
    d = cb - ca
    separated = np.zeros(len(d), dtype=bool)
    for yaw in (ya, ya + np.pi / 2, yb, yb + np.pi / 2):
        axis = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
        ra = 0.5 * (la * np.abs(np.cos(yaw - ya)) + wa * np.abs(np.sin(yaw - ya)))
        rb = 0.5 * (lb * np.abs(np.cos(yaw - yb)) + wb * np.abs(np.sin(yaw - yb)))
        separated |= np.abs((d * axis).sum(-1)) > ra + rb
    return ~separated


def _ego_path(rng: np.random.Generator, cfg: WorldConfig, num: int):
    speed = cfg.ego_speed * rng.uniform(1 - cfg.ego_speed_spread, 1 + cfg.ego_speed_spread)
    yaw_rate = rng.uniform(-cfg.ego_max_yaw_rate, cfg.ego_max_yaw_rate)
    heading0 = rng.uniform(-np.pi, np.pi)
    t = np.arange(num) * cfg.frame_interval
    heading = heading0 + yaw_rate * t
    if abs(yaw_rate) < 1e-6:
        xy = np.stack([np.cos(heading0) * speed * t, np.sin(heading0) * speed * t], axis=1)
    else:
        r = speed / yaw_rate
        xy = np.stack([r * (np.sin(heading) - np.sin(heading0)), -r * (np.cos(heading) - np.cos(heading0))], axis=1)
    return speed, yaw_rate, heading0, xy, heading


def _road_point(s: float, speed: float, yaw_rate: float, heading0: float):
    """Point and tangent heading of the ego's route at arc length s (extrapolated beyond the scene)."""
    if speed <= 1e-6:  # a parked ego: the road still runs straight ahead of it
        return np.array([np.cos(heading0), np.sin(heading0)]) * s, heading0
    t = s / speed
    heading = heading0 + yaw_rate * t
    if abs(yaw_rate) < 1e-6:
        return np.array([np.cos(heading0), np.sin(heading0)]) * s, heading
    r = speed / yaw_rate
    return np.array([r * (np.sin(heading) - np.sin(heading0)), -r * (np.cos(heading) - np.cos(heading0))]), heading


def _placement(rng: np.random.Generator, name: str, moving: bool):
    """Lateral offset from the route (m, + = left) and heading relative to the route."""
    side = rng.choice([-1.0, 1.0])
    if name in ("car", "truck", "trailer", "bus"):
        if moving:
            lane = rng.choice([-3.5, 3.5, 7.0])
            return lane + rng.normal(0, 0.2), (0.0 if lane < 0 else np.pi) + rng.normal(0, 0.03)
        return side * rng.uniform(6.0, 7.5), rng.choice([0.0, np.pi]) + rng.normal(0, 0.08)
    if name == "construction_vehicle":
        return side * rng.uniform(9.0, 16.0), rng.uniform(-np.pi, np.pi)
    if name in ("bicycle", "motorcycle"):
        if moving:
            return side * rng.uniform(4.8, 5.6), (0.0 if side < 0 else np.pi) + rng.normal(0, 0.05)
        return side * rng.uniform(8.5, 10.0), rng.uniform(-np.pi, np.pi)
    if name == "pedestrian":
        heading = (
            rng.choice([0.0, np.pi, np.pi / 2, -np.pi / 2]) + rng.normal(0, 0.2)
            if moving
            else rng.uniform(-np.pi, np.pi)
        )
        return side * rng.uniform(8.5, 12.0), heading
    if name == "traffic_cone":
        return side * rng.uniform(2.8, 5.0), rng.uniform(-np.pi, np.pi)
    return side * rng.uniform(4.5, 6.0), rng.normal(0, 0.05)  # barrier, along the road


def _base_color(rng: np.random.Generator, class_index: int) -> np.ndarray:
    base = np.array(CLASSES[class_index].color, dtype=np.float64) / 255.0
    return np.clip(base * rng.uniform(0.8, 1.1) + rng.normal(0, 0.03, 3), 0.05, 1.0)


def simulate_scene(cfg: WorldConfig, scene_index: int) -> SceneSim:
    rng = np.random.default_rng([cfg.seed, scene_index])
    F = cfg.frames
    speed, yaw_rate, heading0, ego_xy, ego_heading = _ego_path(rng, cfg, F)
    grade = rng.uniform(-cfg.ground_grade, cfg.ground_grade, 2)
    ground = np.array([grade[0], grade[1], 0.0])
    ego = np.stack([se3(rot_z(h), [x, y, ground[0] * x + ground[1] * y]) for (x, y), h in zip(ego_xy, ego_heading)])
    route_len = speed * cfg.frame_interval * (F - 1)
    t = np.arange(F) * cfg.frame_interval

    objects: list[SimObject] = []
    order = list(range(len(CLASSES)))
    order += list(
        rng.choice(len(CLASSES), size=cfg.objects_per_scene - len(CLASSES), p=_CLASS_WEIGHTS / _CLASS_WEIGHTS.sum())
    )
    for n, class_index in enumerate(order):
        info = CLASSES[int(class_index)]
        # the first object of each class is placed along the driven part of the route, so that every
        # class is seen up close in every scene
        s_range = (0.0, max(route_len, 30.0)) if n < len(CLASSES) else (-30.0, route_len + 60.0)
        for _attempt in range(30):
            can_move = info.moving_speed[1] > 0
            moving = bool(can_move and rng.random() < cfg.moving_fraction)
            size = np.array(info.size_wlh) * np.clip(1 + rng.normal(0, cfg.size_spread, 3), 0.7, 1.3)
            s = rng.uniform(*s_range)
            offset, rel_heading = _placement(rng, info.name, moving)
            p, tangent = _road_point(s, speed, yaw_rate, heading0)
            normal = np.array([-np.sin(tangent), np.cos(tangent)])
            start = p + offset * normal
            yaw = tangent + rel_heading
            v = rng.uniform(*info.moving_speed) * np.array([np.cos(yaw), np.sin(yaw)]) if moving else np.zeros(2)
            # moving objects pass through the spot at a random time of the scene
            t0 = rng.uniform(0, t[-1]) if moving else 0.0
            if n < len(CLASSES) and speed > 0.1:
                t0 = float(np.clip(s / speed, 0.0, t[-1]))  # there when the ego passes by
            xy = start + (t[:, None] - t0) * v
            footprint = (xy, np.full(F, yaw), size[1], size[0])
            if np.any(_overlap(footprint, (ego_xy, ego_heading, EGO_LENGTH + 2.0, EGO_WIDTH + 1.0))):
                continue
            if any(
                np.any(_overlap(footprint, (o.centers[:, :2], o.yaws, o.size_wlh[1] + 0.4, o.size_wlh[0] + 0.4)))
                for o in objects
            ):
                continue
            break
        else:
            continue
        alive = np.ones(F, dtype=bool)
        if rng.random() < cfg.new_object_rate:
            alive[: rng.integers(1, F)] = False
        z = ground[0] * xy[:, 0] + ground[1] * xy[:, 1] + size[2] / 2
        l, w, h = size[1], size[0], size[2]
        parts = [
            Part(np.array([cx * l, cy * w, cz * h]), np.array([sl * l, sw * w, sh * h]))
            for cx, cy, cz, sl, sw, sh in _PARTS[info.name]
        ]
        objects.append(
            SimObject(
                index=len(objects),
                class_index=int(class_index),
                size_wlh=size,
                centers=np.column_stack([xy, z]),
                yaws=np.full(F, yaw),
                velocities=np.tile(v, (F, 1)),
                alive=alive,
                moving=moving,
                parts=parts,
                color=_base_color(rng, int(class_index)),
                texture_seed=int(rng.integers(1, 2**31 - 1)),
                pattern=_PATTERN[info.name],
                cues=_CUES.get(info.name, ""),
                two_tone=cfg.orientation_cues == "two-tone" and info.name in _CUES,
            )
        )

    occluders = []
    for _ in range(cfg.occluders_per_scene):
        s = rng.uniform(0.0, route_len + 50.0)
        p, tangent = _road_point(s, speed, yaw_rate, heading0)
        side = rng.choice([-1.0, 1.0])
        offset = side * rng.uniform(7.5, 12.0)
        xy = p + offset * np.array([-np.sin(tangent), np.cos(tangent)])
        extent = np.array([rng.uniform(1.0, 6.0), rng.uniform(0.4, 2.0), rng.uniform(1.5, 3.5)])
        yaw = float(tangent + rng.normal(0, 0.1))
        footprint = (np.tile(xy, (F, 1)), np.full(F, yaw), extent[0], extent[1])
        if any(
            np.any(_overlap(footprint, (o.centers[:, :2], o.yaws, o.size_wlh[1] + 0.4, o.size_wlh[0] + 0.4)))
            for o in objects
        ):
            continue
        if np.any(_overlap(footprint, (ego_xy, ego_heading, EGO_LENGTH + 2.0, EGO_WIDTH + 1.0))):
            continue
        z = ground[0] * xy[0] + ground[1] * xy[1] + extent[2] / 2
        occluders.append(
            Occluder(
                np.array([xy[0], xy[1], z]),
                yaw,
                extent,
                np.clip(rng.uniform(0.35, 0.75) + rng.normal(0, 0.04, 3), 0, 1),
                int(rng.integers(1, 2**31 - 1)),
            )
        )

    start_us = 1_533_151_603_000_000 + scene_index * 3_600_000_000
    timestamps = start_us + np.round(t * 1e6).astype(np.int64)
    return SceneSim(scene_index, f"scene-{scene_index:04d}", timestamps, ego, float(speed), ground, objects, occluders)
