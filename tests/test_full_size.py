"""The paper's full-size path on the CPU (issue 17): a 1600x900 synthetic world, two training iterations and
an eval of 2 samples of stereomv2d-s-r50 at 1408x512 and stereomv2d-t-r50 at 1600x640 (Faster R-CNN, up to
450 queries, the paper's 6-layer decoder), each in its own process so that its peak memory is its own."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SMV2D = str(Path(sys.executable).parent / "smv2d")


@pytest.mark.slow
@pytest.mark.parametrize("preset,size", [("stereomv2d-s-r50", "1408x512"), ("stereomv2d-t-r50", "1600x640")])
def test_full_size_dry_run(preset, size, tmp_path_factory, capsys):
    root = tmp_path_factory.getbasetemp() / "full_size"  # the world is shared by both presets
    run = subprocess.run([SMV2D, "bench", preset, "--full-size", "--out", str(root / "reports"),
                          "--work-dir", str(root / "work")], capture_output=True, text=True, timeout=1200)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    result = json.loads((root / "reports" / f"dry_run_{preset}.json").read_text())
    assert result["input"] == size and result["world"] == "1600x900" and result["detector"] == "faster_rcnn"
    assert result["iterations"] == 2 and result["eval_samples"] == 2 and result["max_queries"] == 450
    assert result["decoder"].startswith("6 layers, 256-d") and result["final_loss"] > 0
    assert (root / "reports" / "dry_run.md").is_file()
    with capsys.disabled():
        print(f"\n{preset} at {size}: {result['s_per_iteration']} s per training iteration, eval of 2 samples "
              f"{result['eval_s']} s, peak memory {result['peak_rss_mb']} MB (world {result['world_s']} s)")
