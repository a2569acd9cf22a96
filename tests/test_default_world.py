"""`smv2d data synth` and the embedded default world (cache, reuse, regeneration on a version change)."""

import json

import pytest

from smv2d.cli.app import main
from smv2d.config import PRESETS
from smv2d.data import default_world as dw
from smv2d.data.factory import build_dataset
from smv2d.data.synth import generate as gen
from smv2d.data.synth.world import WorldConfig

TINY = WorldConfig(scenes=2, frames=2, image_size=(96, 64), objects_per_scene=10)


def test_cli_synth_writes_a_world(tmp_path, capsys):
    out = tmp_path / "w"
    with pytest.raises(SystemExit) as e:
        main(
            [
                "data",
                "synth",
                "--out",
                str(out),
                "--scenes",
                "2",
                "--frames",
                "2",
                "--image-size",
                "96x64",
                "--objects",
                "10",
                "--seed",
                "5",
            ]
        )
    assert e.value.code in (0, None)
    manifest = json.loads((out / gen.MANIFEST).read_text())
    assert manifest["world"]["seed"] == 5 and manifest["world"]["image_size"] == [96, 64]
    assert "frames/s" in capsys.readouterr().out


def test_cli_synth_bad_size(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["data", "synth", "--out", str(tmp_path / "w"), "--image-size", "big"])
    assert e.value.code == 1 and "expected WIDTHxHEIGHT" in capsys.readouterr().err


def test_default_world_is_generated_once_and_regenerated_on_a_version_change(tmp_path, monkeypatch):
    monkeypatch.setattr(dw, "DEFAULT_WORLD", TINY)
    calls = []
    real = dw.generate
    monkeypatch.setattr(dw, "generate", lambda *a, **k: calls.append(a) or real(*a, **k))
    root = dw.default_world("nuscenes", TINY, progress=False)
    assert root.parent.parent == tmp_path / "cache" and len(calls) == 1
    assert dw.default_world("nuscenes", TINY, progress=False) == root and len(calls) == 1
    monkeypatch.setattr(dw, "GENERATOR_VERSION", "999")
    monkeypatch.setattr(gen, "GENERATOR_VERSION", "999")
    new_root = dw.default_world("nuscenes", TINY, progress=False)
    assert len(calls) == 2 and "g999" in new_root.name
    assert json.loads((new_root / gen.MANIFEST).read_text())["generator_version"] == "999"


def test_synth_preset_opens_the_default_world(monkeypatch):
    monkeypatch.setitem(dw.WORLDS, "default", TINY)
    cfg = PRESETS["synth-cpu"]
    ds = build_dataset(cfg.data, cfg.data.val_split, progress=False)
    assert len(ds) == 2 and ds[1].previous is not None


def test_world_knobs_are_config_fields_and_each_world_is_cached_by_them(tmp_path, monkeypatch):
    """data.world_* reshape the embedded world (a row's config hash covers its world); the defaults open the
    default world itself (no regeneration); a real dataset refuses them; bad values name the field."""
    import dataclasses

    import numpy as np

    from smv2d.config import apply_overrides
    from smv2d.config.schema import DataConfig
    from smv2d.data.factory import resolve_dataroot, world_config
    from smv2d.data.synth.world import simulate_scene
    from smv2d.errors import ConfigError

    assert world_config(DataConfig(dataset="synth")) == dw.DEFAULT_WORLD
    parked = world_config(DataConfig(dataset="synth", synth_world="small", world_ego_speed=0.0, world_occluders=0))
    assert parked.ego_speed == 0.0 and parked.occluders_per_scene == 0 and parked.scenes == dw.SMALL_WORLD.scenes
    scene = simulate_scene(parked, 0)
    assert np.allclose(scene.ego_to_world[:, :3, 3], scene.ego_to_world[0, :3, 3]) and not scene.occluders
    moving = simulate_scene(dataclasses.replace(parked, ego_speed=8.0), 0)
    assert np.linalg.norm(moving.ego_to_world[-1, :3, 3] - moving.ego_to_world[0, :3, 3]) > 5.0
    assert dw.default_world_path("nuscenes", parked) != dw.default_world_path("nuscenes", dw.SMALL_WORLD)
    cfg = apply_overrides(PRESETS["synth-cpu"], ["data.world_ego_speed=0"])
    from smv2d.ablation.runner import config_key

    assert config_key(cfg) != config_key(PRESETS["synth-cpu"])
    current = config_key(PRESETS["synth-cpu"])
    with monkeypatch.context() as m:  # the default world itself is in the key (e.g. a larger validation split)
        m.setitem(dw.WORLDS, "default", dataclasses.replace(dw.DEFAULT_WORLD, scenes=12, val_fraction=0.25))
        assert config_key(PRESETS["synth-cpu"]) != current
    assert config_key(PRESETS["synth-cpu"]) == current
    with pytest.raises(ConfigError, match=r"data.world_ego_speed set with data.dataset = nuscenes.*synth"):
        resolve_dataroot(
            DataConfig(dataset="nuscenes", dataroot=str(tmp_path), version="v1.0-mini", world_ego_speed=0.0)
        )
    with pytest.raises(ConfigError, match=r"data.world_moving_fraction.*1.5 must be in \[0, 1\]"):
        apply_overrides(PRESETS["synth-cpu"], ["data.world_moving_fraction=1.5"])


def test_a_larger_world_keeps_the_training_scenes_and_grows_validation():
    """The default world grew its validation split (12 -> 18 scenes, val_fraction 0.25 -> 0.5) on the promise that
    a scene depends only on (seed, scene index): the training scenes, and the checkpoints trained on them, stay."""
    import dataclasses

    import numpy as np

    from smv2d.data.synth.generate import scene_splits
    from smv2d.data.synth.world import simulate_scene

    before = dataclasses.replace(dw.DEFAULT_WORLD, scenes=12, val_fraction=0.25)
    assert scene_splits(before)[:9] == scene_splits(dw.DEFAULT_WORLD)[:9] == ["train"] * 9
    assert scene_splits(before).count("val") == 3 and scene_splits(dw.DEFAULT_WORLD).count("val") == 9
    for index in (0, 8):
        a, b = simulate_scene(before, index), simulate_scene(dw.DEFAULT_WORLD, index)
        assert np.array_equal(a.ego_to_world, b.ego_to_world) and np.array_equal(a.timestamps_us, b.timestamps_us)
        assert (
            len(a.objects) == len(b.objects) > 0
            and repr(a.occluders) == repr(b.occluders)
            and all(repr(x) == repr(y) for x, y in zip(a.objects, b.objects))
        )  # SimObject holds arrays: compared by repr


def test_two_tone_orientation_cues_show_the_heading_from_the_side_and_keep_the_default_world():
    """data.world_orientation_cues (ours): `two-tone` lightens the front half and darkens the back half of the
    objects with a heading (seen from the side too); the default `faces` leaves the world's identity (cache folder,
    config keys) as it was before the knob existed."""
    import dataclasses

    import numpy as np

    from smv2d.config import apply_overrides
    from smv2d.config.schema import DataConfig
    from smv2d.data.classes import CLASS_NAMES
    from smv2d.data.factory import world_config
    from smv2d.data.synth.render import _shade, _Solid
    from smv2d.data.synth.world import _CUES, simulate_scene, world_identity
    from smv2d.errors import ConfigError

    faces = dw.SMALL_WORLD
    tone = world_config(DataConfig(dataset="synth", synth_world="small", world_orientation_cues="two-tone"))
    assert tone == dataclasses.replace(faces, orientation_cues="two-tone")
    assert "orientation_cues" not in world_identity(faces) and world_identity(tone)["orientation_cues"] == "two-tone"
    assert dw.default_world_path("nuscenes", tone) != dw.default_world_path("nuscenes", faces)
    objects = simulate_scene(tone, 0).objects
    assert all(o.two_tone == (CLASS_NAMES[o.class_index] in _CUES) for o in objects)
    assert not any(o.two_tone for o in simulate_scene(faces, 0).objects)

    rng = np.random.default_rng(0)
    x = rng.uniform(0.1, 1.9, 400) * np.where(np.arange(400) < 200, 1, -1)  # front half, then back half
    side = np.column_stack([x, np.full(400, 0.9), rng.uniform(-0.5, 0.5, 400)])  # hits on the +y side face
    half = np.array([2.0, 0.9, 0.75])
    for two_tone, lo, hi in ((True, 1.8, 10.0), (False, 0.8, 1.25)):
        solid = _Solid(
            np.zeros(3),
            np.eye(3),
            half,
            0,
            np.zeros(3),
            np.array([0.5, 0.3, 0.3]),
            1,
            "noise",
            half,
            "vehicle",
            two_tone,
        )
        colour = _shade(solid, np.full(400, 1), side, np.tile([0.0, -1.0, 0.0], (400, 1))).mean(axis=1)
        assert lo < colour[:200].mean() / colour[200:].mean() < hi
    with pytest.raises(ConfigError, match="world_orientation_cues"):
        apply_overrides(PRESETS["synth-cpu"], ["data.world_orientation_cues=stripes"])
