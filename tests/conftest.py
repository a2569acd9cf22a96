import pytest

from smv2d.data.synth.generate import generate
from smv2d.data.synth.world import WorldConfig

# A tiny world in which every class is observed in the validation split (checked in the tests).
TINY_WORLD = WorldConfig(scenes=3, frames=4, image_size=(192, 96), objects_per_scene=16, val_fraction=0.5, seed=0)


@pytest.fixture(scope="session")
def nuscenes_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("worlds") / "nuscenes"
    return generate("nuscenes", root, TINY_WORLD, progress=False)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """No test reads or writes the user's cache of default worlds; `smv2d ablate` accepts the suite's development
    tree (uncommitted changes: its dirty-tree refusal is tested on `ablate()` itself)."""
    monkeypatch.setenv("SMV2D_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("SMV2D_ALLOW_DIRTY", "1")


@pytest.fixture(scope="session")
def av2_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("worlds") / "av2"
    return generate("av2", root, TINY_WORLD, progress=False)
