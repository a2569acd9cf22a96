"""`smv2d viz`: every figure renders from a tiny checkpoint as a non-empty PNG of the expected size."""

import json

import pytest
from PIL import Image

from smv2d.cli.app import main
from smv2d.config import PRESETS, apply_overrides
from smv2d.engine.evaluate import evaluate
from smv2d.engine.train import Trainer
from smv2d.viz import figures

TINY = [
    "model.fpn_channels=32",
    "model.embed_dims=32",
    "model.num_heads=2",
    "model.ffn_dims=64",
    "model.decoder_layers=1",
    "model.pe_depth_bins=8",
    "data.image_size=128x64",
    "model.max_proposals_per_view=10",
    "train.log_interval=1",
    "train.max_iters=3",
    "train.warmup_iters=1",
    "data.dataset=nuscenes",
    "data.version=v1.0-synth",
]


@pytest.fixture(scope="module")
def checkpoint(nuscenes_world, tmp_path_factory):
    work = tmp_path_factory.mktemp("viz") / "run"
    cfg = apply_overrides(PRESETS["synth-cpu"], [*TINY, f"data.dataroot={nuscenes_world}"])
    Trainer(cfg, work, progress=False).run()
    evaluate(work / "latest.pth", progress=False)
    return work / "latest.pth"


def test_every_figure_renders_as_a_png_of_the_expected_size(checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["viz", "--checkpoint", str(checkpoint), "--sample", "1", "--out", str(tmp_path)])
    assert e.value.code in (0, None)
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == [
        "ap_eval_synth_val.png",
        "bev_0001.png",
        "cameras_0001.png",
        "queries_0001.png",
        "stereo_eval_synth_val.png",
        "training_curves.png",
    ]
    for name in names:
        path = tmp_path / name
        assert path.stat().st_size > 10_000, name
        with Image.open(path) as im:
            assert im.size == (int(figures.FIG_SIZE[0] * figures.DPI), int(figures.FIG_SIZE[1] * figures.DPI))
            assert len(set(im.convert("L").getdata())) > 10, f"{name} is blank"


def test_bad_sample_index(checkpoint, capsys):
    with pytest.raises(SystemExit) as e:
        main(["viz", "--checkpoint", str(checkpoint), "--sample", "99"])
    assert e.value.code == 1 and "sample index 99 out of range" in capsys.readouterr().err


def test_per_class_bars_read_both_summary_formats(tmp_path):
    nus = tmp_path / "n.json"
    nus.write_text(json.dumps({"mean_dist_aps": {"car": 0.5, "bus": 0.25}}))
    av2 = tmp_path / "a.json"
    av2.write_text(json.dumps({"per_category_AP": {"REGULAR_VEHICLE": 0.4}}))
    assert figures.per_class_from_summary(nus) == {"car": 0.5, "bus": 0.25}
    assert figures.per_class_from_summary(av2) == {"REGULAR_VEHICLE": 0.4}
    assert figures.per_class_ap({"car": 0.5}, tmp_path / "ap.png").stat().st_size > 1000
