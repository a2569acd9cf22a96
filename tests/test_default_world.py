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
        main(["data", "synth", "--out", str(out), "--scenes", "2", "--frames", "2", "--image-size", "96x64",
              "--objects", "10", "--seed", "5"])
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
