"""The embedded default: a synthetic world generated once into a cache directory and reused.

Location: ``$SMV2D_CACHE/worlds/<format>-g<generator version>-<config hash>/`` (default cache
``~/.cache/smv2d``). It is regenerated when the generator's version (or the default world config)
changes; concurrent callers wait on a lock file instead of generating twice.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from pathlib import Path

from smv2d.data.synth.generate import FORMATS, generate, read_manifest
from smv2d.data.synth.world import GENERATOR_VERSION, WorldConfig, world_identity
from smv2d.errors import DataError

CACHE_ENV = "SMV2D_CACHE"
DEFAULT_WORLD = WorldConfig(scenes=18, frames=20, val_fraction=0.5)
"""The default world: 18 scenes (9 train, 9 val: 180 validation samples) of 20 keyframes, 800x450 images, seed 0.
Scenes are drawn from (seed, scene index) and the last ones are validation, so the training scenes are those of
the earlier 12-scene world (9 train, 3 val); only the validation split grew (its noise was most of the seed noise)."""
SMALL_WORLD = WorldConfig(scenes=4, frames=6, image_size=(400, 225), objects_per_scene=24)
"""A small world for smoke runs (CI): 4 scenes (3 train, 1 val) of 6 keyframes, 400x225 images."""
WORLDS = {"default": DEFAULT_WORLD, "small": SMALL_WORLD}
"""The embedded worlds by the name `data.synth_world` takes."""


def cache_dir() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "smv2d")


def default_world_path(fmt: str = "nuscenes", cfg: WorldConfig | None = None) -> Path:
    cfg = cfg or DEFAULT_WORLD
    if fmt not in FORMATS:
        raise DataError(f"unknown dataset format {fmt!r}; valid formats: {', '.join(FORMATS)}")
    digest = hashlib.sha1(json.dumps(world_identity(cfg), sort_keys=True).encode()).hexdigest()[:10]
    return cache_dir() / "worlds" / f"{fmt}-g{GENERATOR_VERSION}-{digest}"


def is_current(root: Path) -> bool:
    manifest = read_manifest(root)
    return bool(manifest) and manifest.get("generator_version") == GENERATOR_VERSION


def default_world(fmt: str = "nuscenes", cfg: WorldConfig | None = None, progress: bool = True) -> Path:
    """Path of the default world in ``fmt``, generating it first if it is missing or stale."""
    cfg = cfg or DEFAULT_WORLD
    root = default_world_path(fmt, cfg)
    if is_current(root):
        return root
    from smv2d.utils.io import check_writable

    check_writable(root.parent, f"the cache of default worlds (${CACHE_ENV}, default ~/.cache/smv2d):")
    root.parent.mkdir(parents=True, exist_ok=True)
    with open(root.parent / f".{root.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not is_current(root):
            generate(fmt, root, cfg, overwrite=True, progress=progress)
    return root
