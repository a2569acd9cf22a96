"""Vectorised ray casting of the synthetic world: cameras (z-buffered, textured) and a spinning lidar.

Each box part is intersected only with the pixels inside its projected 2D rectangle (cost ~ covered
pixels, docs/design.md#cost-facts). Textures are hashed on the surface (object frame for objects, world frame for
the ground), so the same surface point has the same colour in every frame: temporal stereo has
something to match.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from smv2d.data.synth.world import SceneSim
from smv2d.geometry import invert_se3, project_box_to_image, rot_z

_SUN = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
MAX_RANGE = 120.0


def _hash01(ix, iy, iz, seed: int) -> np.ndarray:
    """A deterministic pseudo-random value in [0, 1) per integer cell (vectorised)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (iz.astype(np.int64) * 83492791) ^ seed
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float64) / 65536.0


@dataclass
class _Solid:
    """One box to intersect: a part of an object (object_id >= 0) or an occluder (object_id = -2)."""

    center: np.ndarray  # (3,) world
    R: np.ndarray  # (3, 3) local -> world
    half: np.ndarray  # (3,) half extents
    object_id: int
    obj_offset: np.ndarray  # (3,) part offset in its object's frame (for texture coordinates)
    color: np.ndarray
    seed: int
    pattern: str
    obj_half: np.ndarray  # (3,) the object's half size (length, width, height)
    cues: str = ""
    two_tone: bool = False


def solids_at(scene: SceneSim, frame: int) -> list[_Solid]:
    out = []
    for obj in scene.objects:
        if not obj.alive[frame]:
            continue
        R = rot_z(obj.yaws[frame])
        half_obj = np.array([obj.size_wlh[1], obj.size_wlh[0], obj.size_wlh[2]]) / 2
        for part in obj.parts:
            out.append(
                _Solid(
                    obj.centers[frame] + R @ part.offset,
                    R,
                    part.extent / 2,
                    obj.index,
                    part.offset,
                    obj.color,
                    obj.texture_seed,
                    obj.pattern,
                    half_obj,
                    obj.cues,
                    obj.two_tone,
                )
            )
    for occ in scene.occluders:
        out.append(
            _Solid(
                occ.center,
                rot_z(occ.yaw),
                occ.extent / 2,
                -2,
                np.zeros(3),
                occ.color,
                occ.texture_seed,
                "panels",
                occ.extent / 2,
            )
        )
    return out


def _intersect(solid: _Solid, origin: np.ndarray, dirs: np.ndarray):
    """Ray / oriented-box slab test. Returns (t, hit mask, face axis, local hit points)."""
    o = solid.R.T @ (origin - solid.center)
    d = dirs @ solid.R  # (N, 3) local directions
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-solid.half - o) * inv
        t2 = (solid.half - o) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    tmin = np.where(np.isnan(tmin), -np.inf, tmin)
    tmax = np.where(np.isnan(tmax), np.inf, tmax)
    tnear = tmin.max(axis=1)
    tfar = tmax.min(axis=1)
    hit = (tnear <= tfar) & (tnear > 1e-3)
    axis = tmin.argmax(axis=1)
    p = o + np.where(hit, tnear, 0.0)[:, None] * d  # rays that miss have an infinite tnear
    return tnear, hit, axis, p


def _shade(solid: _Solid, axis: np.ndarray, p_local: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    n_local = np.zeros_like(p_local)
    rows = np.arange(len(axis))
    n_local[rows, axis] = np.sign(p_local[rows, axis])
    n_world = n_local @ solid.R.T
    light = 0.45 + 0.55 * np.clip(n_world @ _SUN, 0.0, 1.0)
    q = p_local + solid.obj_offset  # object-frame coordinates: one texture space per object
    cell = np.floor(q / 0.12).astype(np.int64)
    noise = _hash01(cell[:, 0], cell[:, 1], cell[:, 2], solid.seed)
    coarse = _hash01(*np.floor(q / 0.5).astype(np.int64).T, solid.seed + 7)
    tex = 0.75 + 0.3 * noise + 0.15 * coarse
    color = np.broadcast_to(solid.color, p_local.shape).copy()
    rel_z = (q[:, 2] + solid.obj_half[2]) / (2 * solid.obj_half[2])  # 0 at the bottom, 1 at the top
    if solid.pattern == "windows":
        band = (rel_z > 0.55) & (rel_z < 0.8) & (axis != 2)
        color[band] = [0.15, 0.2, 0.25]
    elif solid.pattern == "stripes":
        stripe = (np.floor((q[:, 0] + q[:, 1] + q[:, 2]) / 0.3).astype(np.int64) % 2) == 0
        color[stripe] = [0.95, 0.95, 0.95]
    elif solid.pattern == "bands":
        color[(rel_z > 0.45) & (rel_z < 0.6)] = [0.97, 0.97, 0.97]
    elif solid.pattern == "panels":
        seam = (np.abs((q[:, 0] / 1.2) - np.round(q[:, 0] / 1.2)) < 0.03) & (axis != 0)
        tex = np.where(seam, 0.4, tex)
    if solid.two_tone:  # ours (orientation_cues = two-tone): the heading shows from the side too
        front_half = q[:, 0] > 0
        color[front_half] = 0.45 * color[front_half] + 0.55 * np.array(GRILLE)
        color[~front_half] *= 0.45
    if solid.cues:
        _front_and_back(solid.cues, color, q / solid.obj_half, n_local[:, 0], rel_z)
    return np.clip(color * (light * tex)[:, None], 0.0, 1.0)


HEAD_LAMP, TAIL_LAMP, GRILLE, GLASS, FACE, HAIR = (
    [1.0, 0.95, 0.6],
    [0.85, 0.03, 0.03],
    [0.92, 0.92, 0.88],
    [0.1, 0.14, 0.2],
    [0.9, 0.68, 0.52],
    [0.1, 0.07, 0.04],
)


def _front_and_back(cues: str, color: np.ndarray, rel: np.ndarray, facing_x: np.ndarray, rel_z: np.ndarray) -> None:
    """Mark the object's front (+x, its heading) and back so that its orientation can be seen at the CPU presets'
    small input sizes, where an object is a few feature cells (in place): whole faces, not small lamps.
    rel: object-frame hit points over the object's half size (-1..1); facing_x: the face normal's x sign."""
    front, back = (facing_x > 0) & (rel[:, 0] > 0.97), (facing_x < 0) & (rel[:, 0] < -0.97)
    side = np.abs(rel[:, 1])
    if cues in ("vehicle", "trailer"):
        color[back & (rel_z < 0.5)] = TAIL_LAMP  # a red band across the back
        if cues == "vehicle":
            color[front & (rel_z < 0.5)] = GRILLE  # a light front with yellow head lamps
            color[front & (side > 0.5) & (rel_z > 0.15) & (rel_z < 0.4)] = HEAD_LAMP
            color[(facing_x > 0) & (rel_z > 0.6) & (side < 0.85) & (rel[:, 0] > -0.5)] = GLASS  # windscreen
    elif cues == "cycle":
        color[front] = HEAD_LAMP
        color[back] = TAIL_LAMP
    elif cues == "pedestrian":
        head, torso = rel_z > 0.84, (rel_z > 0.4) & (rel_z <= 0.84)
        color[head & (facing_x > 0)] = FACE
        color[head & (facing_x <= 0)] = HAIR
        color[torso & (facing_x < 0) & (rel[:, 0] < 0)] = HAIR  # a dark backpack


def _ground_color(xy: np.ndarray, seed: int) -> np.ndarray:
    fine = _hash01(*np.floor(xy / 0.2).astype(np.int64).T, np.zeros(len(xy), np.int64), seed)
    patch = _hash01(*np.floor(xy / 3.0).astype(np.int64).T, np.ones(len(xy), np.int64), seed)
    g = 0.28 + 0.12 * fine + 0.1 * patch
    return np.stack([g, g * 0.98, g * 0.95], axis=1)


@functools.lru_cache(maxsize=32)
def _camera_rays(K_bytes: bytes, W: int, H: int) -> np.ndarray:
    """Per-pixel ray directions in the camera frame (z = 1), shared by every frame of a camera."""
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(W * H)], axis=1)
    rays = pix @ np.linalg.inv(K).T
    rays.setflags(write=False)
    return rays


@dataclass
class CameraRender:
    image: np.ndarray  # (H, W, 3) uint8
    visible_pixels: dict[int, int]  # object index -> pixels where it is the nearest surface
    covered_pixels: dict[int, int]  # object index -> pixels it covers ignoring other objects


def render_camera(
    scene: SceneSim, frame: int, solids: list[_Solid], K: np.ndarray, cam_to_world: np.ndarray, size: tuple[int, int]
) -> CameraRender:
    W, H = size
    R, origin = cam_to_world[:3, :3], cam_to_world[:3, 3]
    dirs = _camera_rays(K.tobytes(), W, H) @ R.T  # z = 1 in the camera: t along a ray is the camera depth

    # ground plane z = a x + b y + c, and the sky
    normal = np.array([-scene.ground[0], -scene.ground[1], 1.0])
    denom = dirs @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = (scene.ground[2] - origin @ normal) / denom
    ground_ok = (denom < -1e-9) & (t_ground > 0) & (t_ground < MAX_RANGE)
    zbuf = np.where(ground_ok, t_ground, np.inf)
    color = np.empty((W * H, 3))
    sky_dirs = dirs[~ground_ok]
    elev = sky_dirs[:, 2] / np.sqrt((sky_dirs * sky_dirs).sum(axis=1))
    color[~ground_ok] = np.clip(np.stack([0.55 + 0.25 * elev, 0.7 + 0.2 * elev, 0.9 + 0.1 * elev], axis=1), 0, 1)
    hits = origin + t_ground[ground_ok, None] * dirs[ground_ok]
    color[ground_ok] = _ground_color(hits[:, :2], scene.index * 7919 + 1)
    ids = np.full(W * H, -1, dtype=np.int64)

    world_to_cam = invert_se3(cam_to_world)
    covered: dict[int, np.ndarray] = {}
    for solid in solids:
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * solid.half
        corners_cam = (corners @ solid.R.T + solid.center) @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        corners_cam = corners_cam[[7, 5, 4, 6, 3, 1, 0, 2]]  # any order works for the extent
        rect = project_box_to_image(corners_cam, K, (W, H))
        if rect is None:
            continue
        x1, y1 = int(np.floor(rect[0])), int(np.floor(rect[1]))
        x2, y2 = int(np.ceil(rect[2])), int(np.ceil(rect[3]))
        idx = (np.arange(y1, y2)[:, None] * W + np.arange(x1, x2)[None, :]).ravel()
        t, hit, axis, p = _intersect(solid, origin, dirs[idx])
        if solid.object_id >= 0:
            cov = covered.setdefault(solid.object_id, np.zeros(W * H, dtype=bool))
            cov[idx[hit]] = True
        front = hit & (t < zbuf[idx])
        if not front.any():
            continue
        sel = idx[front]
        zbuf[sel] = t[front]
        ids[sel] = solid.object_id
        color[sel] = _shade(solid, axis[front], p[front], dirs[sel])

    image = (color.reshape(H, W, 3) * 255.0 + 0.5).astype(np.uint8)
    visible_ids, counts = np.unique(ids[ids >= 0], return_counts=True)
    return CameraRender(
        image, dict(zip(visible_ids.tolist(), counts.tolist())), {k: int(m.sum()) for k, m in covered.items()}
    )


# A 32-beam spinning lidar (nuScenes' HDL-32E: -30.67 to +10.67 degrees).
LIDAR_ELEVATIONS = np.deg2rad(np.linspace(-30.67, 10.67, 32))
LIDAR_AZIMUTHS = 1024


@dataclass
class LidarSweep:
    points: np.ndarray  # (N, 3) in the lidar frame
    ring: np.ndarray  # (N,) beam index
    intensity: np.ndarray  # (N,)
    object_points: dict[int, int]  # object index -> number of returns


def cast_lidar(scene: SceneSim, solids: list[_Solid], lidar_to_world: np.ndarray) -> LidarSweep:
    az = np.arange(LIDAR_AZIMUTHS) * (2 * np.pi / LIDAR_AZIMUTHS)
    el, azg = np.meshgrid(LIDAR_ELEVATIONS, az, indexing="ij")
    d_lidar = np.stack([np.cos(el) * np.cos(azg), np.cos(el) * np.sin(azg), np.sin(el)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(len(LIDAR_ELEVATIONS)), LIDAR_AZIMUTHS)
    R, origin = lidar_to_world[:3, :3], lidar_to_world[:3, 3]
    dirs = d_lidar @ R.T
    normal = np.array([-scene.ground[0], -scene.ground[1], 1.0])
    denom = dirs @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = (scene.ground[2] - origin @ normal) / denom
    rng_buf = np.where((denom < -1e-9) & (t_ground > 0), t_ground, np.inf)
    ids = np.full(len(dirs), -1, dtype=np.int64)
    for solid in solids:
        # only the beams whose azimuth can reach this solid
        rel = solid.center - origin
        dist = np.hypot(rel[0], rel[1])
        reach = np.linalg.norm(solid.half)
        if dist - reach > MAX_RANGE:
            continue
        if dist <= reach + 0.5:
            sel = np.arange(len(dirs))
        else:
            yaw_world = np.arctan2(rel[1], rel[0]) - np.arctan2(R[1, 0], R[0, 0])
            span = np.arcsin(min(1.0, reach / dist)) + 1e-3
            delta = np.angle(np.exp(1j * (az - yaw_world)))
            cols = np.nonzero(np.abs(delta) <= span)[0]
            sel = (np.arange(len(LIDAR_ELEVATIONS))[:, None] * LIDAR_AZIMUTHS + cols[None, :]).ravel()
        t, hit, _, _ = _intersect(solid, origin, dirs[sel])
        front = hit & (t < rng_buf[sel])
        rng_buf[sel[front]] = t[front]
        ids[sel[front]] = solid.object_id
    ok = rng_buf < MAX_RANGE
    points = d_lidar[ok] * rng_buf[ok, None]
    hit_ids = ids[ok]
    intensity = np.where(hit_ids >= 0, 60.0, np.where(hit_ids == -2, 30.0, 10.0))
    obj_ids, counts = np.unique(hit_ids[hit_ids >= 0], return_counts=True)
    return LidarSweep(points, ring[ok], intensity, dict(zip(obj_ids.tolist(), counts.tolist())))
