"""scripts/gpu_check.sh's CPU path with tiny sizes: both commands run and reports/bench_gpu.md is written."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_gpu_check_script_runs_its_cpu_path(tmp_path):
    env = {**os.environ, "SMV2D_BIN": str(Path(sys.executable).parent), "SMV2D_GPU_CHECK_DEVICE": "cpu",
           "SMV2D_GPU_CHECK_SIZE": "256x128", "SMV2D_GPU_CHECK_ITERS": "1", "SMV2D_GPU_CHECK_TRAIN_ITERS": "1",
           "SMV2D_GPU_CHECK_OUT": str(tmp_path / "reports"), "SMV2D_GPU_CHECK_WORK": str(tmp_path / "work")}
    run = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_check.sh")], env=env, capture_output=True, text=True,
                         timeout=900)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    report = (tmp_path / "reports" / "bench_gpu.md").read_text()
    assert report.startswith("# GPU check (`scripts/gpu_check.sh`): cpu (no GPU")
    assert "## Benchmark: stereomv2d-s-r50 at 256x128" in report and "## Full-size dry run" in report
    assert "stereo overhead" in report and "it_per_s" in report
