"""The paper's full-size path (issue 17), at a small size: `smv2d bench PRESET --full-size` (the CLI, in this
process) trains two iterations and evaluates 2 samples of stereomv2d-s-r50 and stereomv2d-t-r50 as they are
(Faster R-CNN, ResNet-50, the paper's 6-layer 256-d decoder, the S / T decoder configs), on a small synthetic world
at a small input size with fewer queries and Faster R-CNN samples (issue 40, point 8: the same code, a few times
faster than at the paper's sizes). The sizes themselves (1408x512 / 1600x640 on a 1600x900 world, 450 queries) are
the benchmark's: `smv2d bench PRESET --full-size`, recorded in reports/dry_run.md (reports/README.md gives the
command)."""

import json

import pytest

import smv2d.bench.dry_run as dry_run
from smv2d.cli.app import main

SMALL_WORLD = (400, 225)  # 16:9 as nuScenes' 1600x900
QUERIES_PER_VIEW = 8
SMALL = [
    f"model.max_proposals_per_view={QUERIES_PER_VIEW}",  # 48 queries instead of 450
    "model.rpn_post_nms_top_n=64",
    "model.box_batch_size_per_image=32",  # Faster R-CNN's samples (1000, 512)
    "model.box_head_dims=256",
]  # its box head's width (1024)
"""Sizes only: the presets keep their detector, backbone, decoder (6 layers, 256-d, S / T) and every switch."""


@pytest.mark.parametrize(
    "preset,size,frames",
    [
        ("stereomv2d-s-r50", "256x96", "S"),  # the paper's 1408x512 / 5.5
        ("stereomv2d-t-r50", "320x128", "T"),
    ],
)  # 1600x640 / 5
def test_the_full_size_dry_run_at_a_small_size(preset, size, frames, tmp_path_factory, monkeypatch, capsys):
    root = tmp_path_factory.getbasetemp() / "dry_run"  # the world is shared by both presets
    monkeypatch.setattr(dry_run, "WORLD_SIZE", SMALL_WORLD)  # what the CLI renders (the benchmark: 1600x900)
    with pytest.raises(SystemExit) as exit_:
        main(
            [
                "bench",
                preset,
                "--full-size",
                "--image-size",
                size,
                *(a for s in SMALL for a in ("--set", s)),
                "--out",
                str(root / "reports"),
                "--work-dir",
                str(root / "work"),
            ]
        )
    out, err = capsys.readouterr()
    assert (exit_.value.code or 0) == 0, out[-2000:] + err[-2000:]
    assert "s per training iteration" in out and "dry_run.md" in out
    result = json.loads((root / "reports" / f"dry_run_{preset}.json").read_text())
    assert result["input"] == size and result["world"] == "400x225" and result["detector"] == "faster_rcnn"
    assert result["backbone"] == "resnet50" and result["decoder"] == f"6 layers, 256-d, {frames}-config"
    assert result["iterations"] == 2 and result["eval_samples"] == 2 and result["max_queries"] == 6 * QUERIES_PER_VIEW
    assert result["final_loss"] > 0 and result["peak_rss_mb"] >= result["peak_rss_train_mb"] > 0
    assert (root / "work" / "world_400x225" / "v1.0-synth" / "scene.json").is_file()
    md = (root / "reports" / "dry_run.md").read_text()
    assert md.startswith("# Full-size dry run") and "rendered at 400x225" in md and preset in md
