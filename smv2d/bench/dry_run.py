"""`smv2d bench PRESET --full-size`: the paper's full-size path end to end on any machine (issue 17, point 3).

On a synthetic world rendered at nuScenes' own 1600x900 (2 scenes x 2 frames: one training scene, one validation
scene), the preset as it is (its input size, detector, queries, decoder; random initial weights) trains
``iters`` iterations and evaluates the validation scene's samples through the official evaluator. The
wall time of each phase and the process's peak memory (resident set; on CUDA also the peak allocated) are
written to ``dry_run_<preset>.json``, and ``dry_run.md`` gathers every preset's JSON in the folder, so a GPU
user knows what one training step at the paper's sizes needs. The scores are meaningless (2 iterations)."""

from __future__ import annotations

import json
import platform
import resource
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import pandas as pd
import torch

from smv2d.config import ExperimentConfig, apply_overrides
from smv2d.engine.checkpoint import git_commit
from smv2d.utils.io import atomic_write_text

WORLD_SIZE = (1600, 900)
"""The rendered size of the dry run's world: nuScenes' own. The tests pass a small one (``world_size``) to run the
same code in seconds; the benchmark (``smv2d bench PRESET --full-size``) always renders this."""


def full_size_world(root: Path, progress: bool = False, size: tuple[int, int] | None = None) -> Path:
    """The world of the dry run, ``size`` (default WORLD_SIZE) pixels per camera (generated once, reused while
    its folder is there)."""
    from smv2d.data.synth.generate import generate
    from smv2d.data.synth.world import WorldConfig

    cfg = WorldConfig(
        scenes=2, frames=2, image_size=tuple(size or WORLD_SIZE), objects_per_scene=16, val_fraction=0.5, seed=0
    )
    if (root / "v1.0-synth" / "scene.json").is_file():
        return root
    return generate("nuscenes", root, cfg, progress=progress)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def full_size_dry_run(
    cfg: ExperimentConfig,
    work_dir: Path,
    device: str = "cpu",
    iters: int = 2,
    log: Callable[[str], None] = print,
    world_size: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """Train ``iters`` iterations of ``cfg`` as it is and evaluate the validation scene on the dry run's world
    (``world_size``, default WORLD_SIZE: the tests shrink it, with the preset's input size and queries, to run
    this path in seconds). -> the JSON record ``write_dry_run`` writes."""
    from smv2d.engine.evaluate import evaluate
    from smv2d.engine.train import Trainer

    work_dir = Path(work_dir)
    world_w, world_h = world_size or WORLD_SIZE
    start = time.perf_counter()
    world = full_size_world(work_dir / f"world_{world_w}x{world_h}", size=(world_w, world_h))
    world_s = time.perf_counter() - start
    run = apply_overrides(
        cfg,
        [
            "data.dataset=nuscenes",
            f"data.dataroot={world}",
            "data.version=v1.0-synth",
            "data.train_split=synth_train",
            "data.val_split=synth_val",
            "data.num_workers=0",
            f"train.max_iters={iters}",
            "train.warmup_iters=1",
            f"train.checkpoint_interval={iters}",
            "train.log_interval=1",
            "model.pretrained=",
        ],
    )
    train_dir = work_dir / f"train_{cfg.name}"
    if train_dir.exists():
        import shutil

        shutil.rmtree(train_dir)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="model.frozen_bn = true without model.pretrained")  # random weights
        log(f"{cfg.name}: training {iters} iterations at {run.data.image_size[0]}x{run.data.image_size[1]} on {device}")
        t0 = time.perf_counter()
        result = Trainer(run, train_dir, device=device, progress=False).run()
        train_s = time.perf_counter() - t0
        train_rss = _peak_rss_mb()
        train_cuda = torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else None
        log(f"{cfg.name}: evaluating the validation scene")
        t0 = time.perf_counter()
        ev = evaluate(result.checkpoint, device="cpu" if device == "auto" else device, progress=False)
        eval_s = time.perf_counter() - t0
    log_lines = [json.loads(line) for line in (train_dir / "metrics.jsonl").read_text().splitlines()]
    m = run.model
    return {
        "preset": cfg.name,
        "input": f"{run.data.image_size[0]}x{run.data.image_size[1]}",
        "world": f"{world_w}x{world_h}",
        "detector": m.detector,
        "backbone": m.backbone,
        "backbone_dcn": m.backbone_dcn,
        "decoder": f"{m.decoder_layers} layers, {m.embed_dims}-d, {m.decoder_frames}-config",
        "max_queries": 6 * m.max_proposals_per_view,
        "train_mode": run.train.mode,
        "iterations": result.iterations,
        "it_per_s": round(result.iterations / train_s, 3),
        "world_s": round(world_s, 1),
        "train_s": round(train_s, 1),
        "s_per_iteration": round(train_s / result.iterations, 1),
        "eval_samples": ev["provenance"]["samples"],
        "eval_s": round(eval_s, 1),
        "peak_rss_train_mb": round(train_rss),
        "peak_rss_mb": round(_peak_rss_mb()),
        "peak_cuda_train_mb": None if train_cuda is None else round(train_cuda),
        "final_loss": log_lines[-1]["loss"],
        "mAP (2 iterations: meaningless)": ev["row"].get("mAP"),
        "device": device
        if device != "cpu"
        else f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)",
        "torch": torch.__version__,
        "commit": git_commit(),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }


def write_dry_run(result: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    """``dry_run_<preset>.json`` and ``dry_run.md`` over every ``dry_run_*.json`` in ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    js = atomic_write_text(out_dir / f"dry_run_{result['preset']}.json", json.dumps(result, indent=2))
    rows = [json.loads(p.read_text()) for p in sorted(out_dir.glob("dry_run_*.json"))]
    table = pd.DataFrame(rows).set_index("preset").T.reset_index().rename(columns={"index": "field"})
    lines = [
        "# Full-size dry run (`smv2d bench PRESET --full-size`)",
        "",
        f"Each preset as it is (input size, detector, queries, decoder; random initial weights) trains "
        f"{rows[0]['iterations']} iterations and evaluates {rows[0]['eval_samples']} samples on a synthetic world "
        f"rendered at {rows[0]['world']} (smv2d/bench/dry_run.py). Measured values; peak memory is the "
        "process's resident set (on CUDA also the peak allocated during training). The mAP after 2 "
        "iterations means nothing: the run shows that the full-size path works and what it costs.",
        "",
        table.astype(str).to_markdown(index=False),
        "",
    ]
    md = atomic_write_text(out_dir / "dry_run.md", "\n".join(lines))
    return {"json": js, "md": md}
