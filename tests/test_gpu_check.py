"""scripts/gpu_check.sh's CPU path, shrunk: both of its `smv2d bench` commands run (a small input, a small network:
the script's own knobs) and reports/bench_gpu.md is written from their reports. The commands' own code at the
paper's sizes is tests/test_bench.py's and tests/test_full_size.py's; the real check runs on a CUDA machine
(docs/scripts.md)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHRINK = [
    "model.backbone=resnet18",
    "model.fpn_channels=32",
    "model.embed_dims=32",
    "model.num_heads=2",
    "model.ffn_dims=64",
    "model.decoder_layers=1",
    "model.pe_depth_bins=8",
    "model.max_proposals_per_view=8",
    "model.rpn_post_nms_top_n=64",
    "model.box_batch_size_per_image=32",
    "model.box_head_dims=64",
]


def test_the_gpu_check_script_runs_its_cpu_path(tmp_path):
    env = {
        **os.environ,
        "SMV2D_BIN": str(Path(sys.executable).parent),
        "SMV2D_GPU_CHECK_DEVICE": "cpu",
        "SMV2D_GPU_CHECK_SIZE": "256x96",
        "SMV2D_GPU_CHECK_ITERS": "1",
        "SMV2D_GPU_CHECK_TRAIN_ITERS": "1",
        "SMV2D_GPU_CHECK_ROIS": "24",
        "SMV2D_GPU_CHECK_SET": " ".join(SHRINK),
        "SMV2D_GPU_CHECK_OUT": str(tmp_path / "reports"),
        "SMV2D_GPU_CHECK_WORK": str(tmp_path / "work"),
    }
    run = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_check.sh")], env=env, capture_output=True, text=True, timeout=900
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    report = (tmp_path / "reports" / "bench_gpu.md").read_text()
    assert report.startswith("# GPU check (`scripts/gpu_check.sh`): cpu (no GPU")
    assert "## Benchmark: stereomv2d-s-r50 at 256x96" in report and "## Full-size dry run" in report
    assert "stereo overhead" in report and "it_per_s" in report
    assert "| rois_per_frame " in report and " 24 " in report  # the script passed its knobs on
    dry = (tmp_path / "reports" / "bench_gpu" / "dry_run_stereomv2d-s-r50.json").read_text()
    assert '"max_queries": 48' in dry and '"backbone": "resnet18"' in dry and '"iterations": 1' in dry
