"""``reports/bench_gpu.md`` from what ``scripts/gpu_check.sh`` measured: the card, then the bench report and the
full-size training run of that script, as written (python -m smv2d.bench.gpu_report DIR OUT DEVICE SECONDS)."""

from __future__ import annotations

import sys
from datetime import datetime, timezone
from pathlib import Path

import torch

from smv2d.engine.checkpoint import git_commit
from smv2d.utils.io import atomic_write_text


def card(device: str) -> str:
    if device.startswith("cuda") and torch.cuda.is_available():
        index = torch.device(device).index or 0
        props = torch.cuda.get_device_properties(index)
        return f"{props.name} ({props.total_memory / 2**30:.0f} GiB), CUDA {torch.version.cuda}"
    return f"{device} (no GPU: the script's CPU path, sizes shrunk for the test)"


def write_gpu_report(folder: Path, out: Path, device: str, seconds: float) -> Path:
    folder = Path(folder)
    parts = [
        f"# GPU check (`scripts/gpu_check.sh`): {card(device)}",
        "",
        f"Measured by one run of the script: commit {git_commit()}, "
        f"{datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}, {seconds:.0f} s in all, torch {torch.__version__}. "
        "The sections are the reports the script's two commands wrote, unchanged.",
        "",
    ]
    for name in ("bench.md", "dry_run.md"):
        text = (folder / name).read_text()
        parts += ["---", "", text.replace("\n# ", "\n## ").replace("# ", "## ", 1), ""]
    return atomic_write_text(Path(out), "\n".join(parts))


if __name__ == "__main__":
    folder, out, device, seconds = sys.argv[1:5]
    print(write_gpu_report(Path(folder), Path(out), device, float(seconds)))
