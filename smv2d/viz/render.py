"""`smv2d viz`: render the figures for a checkpoint and samples of a split (or its logs)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from smv2d.config.schema import DataConfig
from smv2d.data.factory import build_dataset, check_same_classes
from smv2d.data.loader import TorchDataset, collate
from smv2d.engine.evaluate import load_model
from smv2d.errors import DataError
from smv2d.viz import figures


def _run_to(model, dataset: TorchDataset, index: int) -> dict[str, Any]:
    """Stream the sample's scene from its start up to ``index`` (so the memory is the real one)."""
    start = index - dataset.source.index_in_scene(index)
    memory = [None]
    for i in range(start, index + 1):
        with torch.no_grad():
            out = model(collate([dataset[i]]), memory, compute_loss=False)
        memory = out["memory"]
    return out


def query_points(model, cfg, aux: dict[str, Any]) -> dict[str, np.ndarray]:
    lo = np.array(cfg.data.point_cloud_range[:3])
    hi = np.array(cfg.data.point_cloud_range[3:])
    if not model.queries.strategy.per_roi:
        fixed, label = model.queries.reference.detach().sigmoid().numpy(), "fixed (learned)"
    else:  # this checkpoint has no learned fixed queries: show PETR's uniform initialisation
        fixed = np.random.default_rng(0).random((cfg.model.num_fixed_queries, 3))
        label = "fixed (uniform init)"
    points = {label: lo + fixed * (hi - lo), "mono": aux["p_mono"].numpy()}
    points["stereo" if "p_stereo" in aux else "stereo (no history: = mono)"] = aux.get(
        "p_stereo", aux["p_mono"]
    ).numpy()
    return points


def render(
    checkpoint: str | Path,
    out_dir: str | Path | None = None,
    samples: list[int] | None = None,
    split: str | None = None,
    data: DataConfig | None = None,
) -> list[Path]:
    checkpoint = Path(checkpoint)
    model, cfg, _ = load_model(checkpoint)
    out_dir = Path(out_dir or checkpoint.parent / "figures")
    data = data or cfg.data
    check_same_classes(cfg.data.dataset, data.dataset, checkpoint)
    from smv2d.engine.evaluate import check_recorded_dataroot

    check_recorded_dataroot(checkpoint, cfg.data, data)
    source = build_dataset(data, split or data.val_split, progress=False)
    dataset = TorchDataset(source, cfg.data.image_size, data.crop_bottom)
    samples = samples if samples is not None else [0]
    bad = [i for i in samples if not 0 <= i < len(dataset)]
    if bad:
        raise DataError(
            f"sample index {bad[0]} out of range: the split has {len(dataset)} samples (0..{len(dataset) - 1})"
        )
    written = []
    for i in samples:
        out = _run_to(model, dataset, i)
        item = dataset[i]
        det, aux = out["detections"][0], {k: (v.cpu() if torch.is_tensor(v) else v) for k, v in out["aux"][0].items()}
        threshold = float(np.quantile(det.scores, 0.9)) if len(det) else 0.0  # an untrained model's scores are low
        written.append(figures.camera_views(item, det, out_dir / f"cameras_{i:04d}.png", threshold, source.format))
        written.append(figures.bird_eye_view(item, det, out_dir / f"bev_{i:04d}.png", threshold))
        written.append(figures.query_locations(item, query_points(model, cfg, aux), out_dir / f"queries_{i:04d}.png"))
    log = checkpoint.parent / "metrics.jsonl"
    if log.is_file():
        written.append(figures.training_curves(log, out_dir / "training_curves.png"))
    for summary in sorted(checkpoint.parent.glob("eval_*/metrics_summary.json")):
        name = summary.parent.name
        written.append(
            figures.per_class_ap(
                figures.per_class_from_summary(summary), out_dir / f"ap_{name}.png", f"per-class AP, {cfg.name}, {name}"
            )
        )
        if (summary.parent / "diagnostics.csv").is_file():
            written.append(
                figures.stereo_diagnostics(
                    summary.parent / "diagnostics.csv",
                    out_dir / f"stereo_{name}.png",
                    f"temporal-stereo diagnostics, {cfg.name}, {name}",
                )
            )
    return written
