"""`smv2d bench PRESET --train-step`: where one training iteration's time goes (issue 15, point 3).

The iteration of `smv2d train` (``Trainer.step``, the same call), split into its phases and timed after ``warmup``
iterations: data (decode, resize, GT boxes: the DataLoader), the previous frame (pair mode's no-grad pass),
forward, backward, optimizer (clip + AdamW + schedule); then ``profile_iters`` more iterations under
``torch.profiler`` for the operator table (self CPU time). Nothing is saved: the run happens in a temporary
work dir. ``baseline`` (the JSON of an earlier run, e.g. at an older commit) adds its columns and the
speed-up to the report.
"""

from __future__ import annotations

import json
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd
import torch

from smv2d.config import ExperimentConfig
from smv2d.engine.checkpoint import git_commit
from smv2d.engine.train import Trainer
from smv2d.utils.io import atomic_write_text

PHASES = ("data", "previous frame", "forward", "backward", "optimizer")


def profile_train_step(
    cfg: ExperimentConfig,
    iters: int = 30,
    warmup: int = 5,
    profile_iters: int = 10,
    top: int = 20,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Phase times (ms per iteration: median, mean) and the profiler's top operators of ``cfg``'s training."""
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, work_dir=tmp, progress=False, device="cpu")
        batches = trainer.batches()

        def step() -> dict[str, float]:
            times = {"start": time.perf_counter()}
            batch = next(batches)
            times["data"] = time.perf_counter()
            trainer.step(batch, lambda phase: times.__setitem__(phase, time.perf_counter()))
            ends = [times[p] for p in ("start", *PHASES)]
            return {p: 1000 * (b - a) for p, a, b in zip(PHASES, ends, ends[1:])}

        trainer.net.train()
        log(f"train-step profile of {cfg.name}: {warmup} warm-up + {iters} timed + {profile_iters} profiled iterations")
        for _ in range(warmup):
            step()
        timed = [step() for _ in range(iters)]
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            for _ in range(profile_iters):
                step()
    phases = {
        p: {"median_ms": float(np.median([s[p] for s in timed])), "mean_ms": float(np.mean([s[p] for s in timed]))}
        for p in PHASES
    }
    totals = [sum(s.values()) for s in timed]
    phases["iteration"] = {"median_ms": float(np.median(totals)), "mean_ms": float(np.mean(totals))}
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total_self = sum(e.self_cpu_time_total for e in events) or 1.0
    operators = [
        {
            "operator": e.key,
            "self CPU ms / it": e.self_cpu_time_total / 1000 / profile_iters,
            "share": e.self_cpu_time_total / total_self,
            "calls / it": e.count / profile_iters,
        }
        for e in events[:top]
    ]
    return {
        "phases": phases,
        "operators": operators,
        "it_per_s": 1000 / phases["iteration"]["mean_ms"],
        "provenance": {
            "preset": cfg.name,
            "commit": git_commit(),
            "iters": iters,
            "warmup": warmup,
            "profile_iters": profile_iters,
            "image_size": "x".join(map(str, cfg.data.image_size)),
            "backbone": cfg.model.backbone,
            "detector": cfg.model.detector,
            "image_bf16": getattr(cfg.model, "image_bf16", False),
            "train_mode": cfg.train.mode,
            "device": f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)",
            "torch": torch.__version__,
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        },
    }


def _table(frame: pd.DataFrame) -> str:
    return frame.to_markdown(index=False, floatfmt=".1f")


def write_train_profile(
    result: dict[str, Any], out_dir: Path, baseline: dict[str, Any] | None = None
) -> dict[str, Path]:
    """``train_profile.md`` / ``.json`` (+ ``train_profile_phases.csv``) in ``out_dir``."""
    out_dir = Path(out_dir)
    prov = result["provenance"]
    label = f"this run ({prov['commit']})"
    rows = []
    for phase, m in result["phases"].items():
        row = {"phase": phase, f"{label} median ms": m["median_ms"], f"{label} mean ms": m["mean_ms"]}
        if baseline:
            b = baseline["phases"][phase]
            row[f"baseline ({baseline['provenance']['commit']}) mean ms"] = b["mean_ms"]
            row["speed-up (mean)"] = b["mean_ms"] / m["mean_ms"] if m["mean_ms"] > 0 else float("nan")
        rows.append(row)
    phases = pd.DataFrame(rows)
    lines = [
        f"# Training-step profile: {prov['preset']} on {prov['device']}",
        "",
        "Measured by `smv2d bench PRESET --train-step` (smv2d/bench/train_step.py): the iteration of `smv2d train`, "
        "timed phase by phase after warm-up, alone on the machine; then the profiler's operator table.",
        "",
        "## Provenance",
        "",
        _table(pd.DataFrame([{"field": k, "value": v} for k, v in prov.items()])),
        "",
        f"## Phases (ms per iteration, {prov['iters']} iterations; {result['it_per_s']:.2f} it/s from the mean)",
        "",
        _table(phases),
        "",
    ]
    if baseline:
        bp = baseline["provenance"]
        lines += [
            f"Baseline: commit {bp['commit']}, measured {bp['date']} on {bp['device']} with the same script "
            f"({baseline['it_per_s']:.2f} it/s). Speed-up of the whole iteration: "
            f"{result['it_per_s'] / baseline['it_per_s']:.2f}x.",
            "",
        ]
    for name, res in [("this run", result)] + ([("baseline", baseline)] if baseline else []):
        ops = pd.DataFrame(res["operators"])
        ops["share"] = [f"{100 * s:.1f} %" for s in ops["share"]]
        lines += [
            f"## Top operators, {name} (commit {res['provenance']['commit']}; torch.profiler, self CPU time, "
            f"{res['provenance']['profile_iters']} iterations)",
            "",
            _table(ops),
            "",
        ]
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {
        "md": atomic_write_text(out_dir / "train_profile.md", "\n".join(lines)),
        "json": atomic_write_text(
            out_dir / "train_profile.json", json.dumps({**result, "baseline": baseline}, indent=1)
        ),
        "csv": atomic_write_text(out_dir / "train_profile_phases.csv", phases.to_csv(index=False)),
    }
    return files
